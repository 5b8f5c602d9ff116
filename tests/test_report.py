"""The demo's HTML report: self-contained, every figure decodes, every section a table; and in
a real headless browser (Chromium via playwright, when installed) every image loads."""

from __future__ import annotations

import json
import os
import shutil
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from tests.conftest import REPO  # noqa: E402
from toolkit.demo_report import (  # noqa: E402
    Attack,
    DemoReport,
    LinesQuery,
    Localization,
    Meta,
    NetworkProtection,
    Quality,
    RealRecording,
    RealRecordings,
    ReconstructionQuality,
    Scores,
    SensorFilter,
    ShippedProtection,
    Simulate,
    SplitInference,
)
from toolkit.eval.results import LocalizeResult, QueryScore  # noqa: E402
from toolkit.records import RecordError  # noqa: E402
from toolkit.report import write_demo_report  # noqa: E402

ARTIFACTS = REPO / "test-artifacts"


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.tables = 0
        self.external: list[str] = []
        self.section: str | None = None  # the section we are in
        self.section_table = False  # whether it has shown its table yet
        self.placed: list[tuple[str | None, bool]] = []  # per image: its section, table above it

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "section":
            self.section, self.section_table = a.get("data-section"), False
        if tag == "img":
            self.images.append(a.get("src") or "")
            self.placed.append((self.section, self.section_table))
        if tag == "table":
            self.tables += 1
            self.section_table = True
        for key in ("src", "href"):
            v = a.get(key)
            if v and not v.startswith("data:"):
                self.external.append(v)


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A demo output directory as `make demo` writes it, at a tiny size."""
    from toolkit.simulator import preset_config, simulate_scene

    out = tmp_path_factory.mktemp("demo")
    room = simulate_scene(out / "scene-room", preset_config("room", duration_s=0.5, width=64, height=48,
                                                            seed=3), txt=False)
    rng = np.random.default_rng(0)
    gt = np.cumsum(rng.normal(0, 0.05, (12, 3)), axis=0)
    queries = [QueryScore(name=f"q{i}", t_us=i, status="ok", inliers=50, server_s=0.03,
                          t_err_m=float(abs(rng.normal(0, 0.05))), r_err_deg=1.0 + i,
                          center_gt=gt[i].tolist(), center_est=(gt[i] + 0.02).tolist()) for i in range(12)]
    queries.append(QueryScore(name="lost", t_us=12, status="too few matches", inliers=0, server_s=0.03,
                              t_err_m=float("inf"), r_err_deg=float("inf"), center_gt=gt[-1].tolist()))
    loc = LocalizeResult(scene=str(room), mode="none", query="points", num_queries=13, num_localized=12,
                         t_err_median_m=0.02, r_err_median_deg=6.0, accuracy=0.92, server_s_median=0.03,
                         num_reference=20, num_registered=20, num_points3D=500, sim3_scale=1.0,
                         sim3_cameras=20, map_t_err_median_m=0.01, map_t_err_max_m=0.03,
                         map_r_err_median_deg=0.3, map_r_err_max_deg=0.9,
                         reference_centers=(gt[::2] + 0.3).tolist(), queries=queries)
    (out / "localize").mkdir()
    (out / "localize" / "result.json").write_text(json.dumps(loc.to_json()))
    (out / "network-protection").mkdir()
    flat = 0.9 + 0.04 * rng.random((48, 64))  # a saturated attack output, like the demo's rear swap
    np.savez(out / "network-protection" / "views.npz", a=rng.random((48, 64)), b=rng.random((48, 64)),
             c=flat)
    np.savez(out / "network-protection" / "shipped-views.npz",
             **{n: rng.random((48, 64)) for n in ("public", "constant", "private", "swap", "reverse")})
    import cv2

    (out / "real").mkdir()
    cv2.imwrite(str(out / "real" / "person.png"), (rng.random((60, 168)) * 255).astype(np.uint8))
    report = DemoReport(
        meta=Meta(date="2026-12-24 12:00 UTC", version="9.9.9", commit="abc123def456"),
        simulate=Simulate(room=str(room), people=str(room), seconds=1.0),
        reconstruction_quality=ReconstructionQuality(blocks=6, network=Quality(ssim=0.43, mae=0.1),
                                                     direct_integration=Quality(ssim=0.33, mae=0.2),
                                                     seconds=2.0),
        split_inference=SplitInference(blocks=3, windows=30, max_abs_diff_vs_torch=1.6e-4,
                                       bytes_up=21_205_704, bytes_down=21_204_644, seconds=3.3),
        localization=Localization(num_reference=20, num_registered=20, num_queries=13, num_localized=12,
                                  accuracy=0.92, t_err_median_m=0.02,
                                  lines_query=LinesQuery(accuracy=0.85, num_localized=12)),
        sensor_filter=SensorFilter(filter="default", face_sharpness_ratio=0.49, ssim_faces=0.44,
                                   ssim_background=0.94, ms_per_block=40.0),
        network_protection=NetworkProtection(epochs=2, server_bundle_holds_device_secrets=False,
                                             last_epoch={"epoch": 2, "recon": 1.0, "mae_private": 0.18,
                                                         "mae_constant": 0.1, "swap_cut_layer": "dec0"}),
        shipped_protection=ShippedProtection(
            held_out_blocks=8, same_room_as_trained=True, legitimate=Scores(mae=0.06, ssim=0.8, corr=0.9),
            constant_image=Scores(mae=0.14, ssim=0.3, corr=0.18),
            weight_swap=Attack(mae=0.16, ssim=0.3, corr=0.08, cut="enc0.lstm", recovers_view=False),
            reverse_engineering=Attack(mae=0.09, ssim=0.5, corr=0.8, decoder="reverse#0",
                                       recovers_view=True)),
        real_recordings=RealRecordings(recordings=[RealRecording(
            file="person.aedat4", what="a person", blocks=2, image=str(out / "real" / "person.png"),
            face_sharpness_ratio=0.88)]))
    report.save(out / "report.json")
    back = DemoReport.load(out / "report.json")
    assert back == report  # what the demo writes reads back whole
    assert back.network_protection is not None and type(back.network_protection.last_epoch["epoch"]) is int
    return out


def test_report_is_self_contained_with_every_figure_and_table(demo_out: Path) -> None:
    page = write_demo_report(demo_out)
    parser = _Page()
    parser.feed(page.read_text())
    assert parser.external == []  # nothing outside the file
    # reconstruction, split, localization, sensor, the shipped run's attacks, the mechanics, the
    # real recordings, time per step
    assert parser.tables == 8
    # event frame, the shipped run's views, the mechanics' views, the real recording, trajectory, CDF
    assert len(parser.images) == 6
    # every figure sits in a section under that section's table
    assert [p for p in parser.placed if not (p[0] and p[1])] == [], parser.placed
    assert [p[0] for p in parser.placed] == ["reconstruction", "localization", "localization",
                                             "shipped", "mechanics", "real"]
    text = page.read_text()
    assert "2026-12-24 12:00 UTC" in text and "9.9.9" in text and "abc123def456" in text  # when, from what
    assert "False" not in text and "True" not in text  # no Python literals
    assert "MB up per window" in text and "0.71" in text  # 21.2 MB over 30 windows, not bytes
    assert "13 queries: too few" in text  # and the interval
    assert "cannot learn the image" in text  # why the 2-epoch private MAE is above the constant's
    at = text.index("data-section='sensor'")
    sensor = text[at:text.index("</section>", at)]
    assert "verdict" in sensor and "blurs the faces" in sensor
    real = text[text.index("data-section='real'"):]
    assert "does not blur them enough" in real  # 0.88 of unfiltered
    assert "Every section" not in text  # the raw fields stay in report.json
    assert "a random line through each keypoint" in text and "0.85" in text  # both query kinds
    attacks = text[text.index("Network-level protection"):text.index("Network-level mechanics")]
    swap_row, reverse_row = attacks.split("<tr>")[3], attacks.split("<tr>")[4]
    assert "weight swap" in swap_row and "stopped" in swap_row
    assert "reverse engineering" in reverse_row and "recovers the view" in reverse_row
    assert "0.43× the constant image" in attacks  # the legitimate output, next to the reference
    import cv2

    for src in parser.images:
        head, data = src.split(",", 1)
        assert head == "data:image/png;base64"
        import base64

        img = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 50 and img.std() > 1  # decodes, not blank


def test_a_report_that_drifted_from_its_types_is_refused(demo_out: Path, tmp_path: Path) -> None:
    """A field renamed, retyped or missing on the writer's side is an error naming it, not a
    table that silently loses a row."""
    good = json.loads((demo_out / "report.json").read_text())
    for change, where in [(lambda r: r["localization"].update(acc=r["localization"].pop("accuracy")),
                           "localization"),
                          (lambda r: r["split_inference"].update(blocks="three"), "split_inference.blocks"),
                          (lambda r: r["meta"].pop("commit"), "commit")]:
        bad = json.loads(json.dumps(good))
        change(bad)
        (tmp_path / "report.json").write_text(json.dumps(bad))
        with pytest.raises(RecordError, match=where):
            DemoReport.load(tmp_path / "report.json")


def test_a_nearly_flat_panel_is_not_blank() -> None:
    """A saturated attack output (the demo's rear swap: 0.90 +- 0.04) is shown stretched, with its
    range in the title, not as a white square; a normal panel keeps the shared [0, 1] scale."""
    import base64

    import cv2

    from toolkit.report import image_row_figure

    rng = np.random.default_rng(1)
    flat = 0.9 + 0.04 * rng.random((48, 64))
    png = base64.b64decode(image_row_figure([("ramp", np.tile(np.linspace(0, 1, 64), (48, 1))),
                                             ("flat", flat)]))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    right = img[img.shape[0] // 3: 2 * img.shape[0] // 3, img.shape[1] // 2:]
    inner = right[:, right.shape[1] // 4: 3 * right.shape[1] // 4]
    assert inner.std() > 30, inner.std()  # the stretched noise is visible
    assert inner.mean() < 200  # not white


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


# flags that keep Chromium off the network this machine does not have (it tries Google's
# hosts at every start otherwise) and off the GPU it does not have
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _render(page_file: Path, shot: Path) -> tuple[list[list[Any]], int]:
    """Open the page in headless Chromium: each image's (loaded, natural width) and the tables."""
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=_chromium(), args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1200, "height": 900})
        page.goto(page_file.as_uri())
        page.wait_for_load_state("load")
        # per image: loaded, its width, under its section's table, the spread of its pixels
        images = page.evaluate("""Array.from(document.images).map(i => {
            const s = i.closest('section'), t = s && s.querySelector('table');
            const under = !!t && !!(t.compareDocumentPosition(i) & Node.DOCUMENT_POSITION_FOLLOWING);
            const c = document.createElement('canvas');
            c.width = i.naturalWidth; c.height = i.naturalHeight;
            const g = c.getContext('2d'); g.drawImage(i, 0, 0);
            const d = g.getImageData(0, 0, c.width, c.height).data;
            let sum = 0, sq = 0, n = 0;
            for (let k = 0; k < d.length; k += 16) { sum += d[k]; sq += d[k] * d[k]; n++; }
            const sd = Math.sqrt(Math.max(sq / n - (sum / n) ** 2, 0));
            return [i.complete, i.naturalWidth, under, sd];
        })""")
        tables = page.evaluate("document.querySelectorAll('table').length")
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    return images, tables


@pytest.mark.skipif(_chromium() is None, reason="no Chromium (apt-get install chromium)")
def test_report_renders_in_a_headless_browser(demo_out: Path) -> None:
    images, tables = _render(write_demo_report(demo_out), ARTIFACTS / "report.png")
    assert len(images) == 6 and all(done and width > 100 for done, width, _, _ in images), images
    assert all(under and spread > 1 for _, _, under, spread in images), images  # placed, not blank
    assert tables == 8


DEMO_OUT = os.environ.get("EVTOOL_DEMO_OUT")


@pytest.mark.skipif(DEMO_OUT is None or _chromium() is None,
                    reason="the real demo's output: EVTOOL_DEMO_OUT=demo-out after `make demo` "
                           "(.ci/run), and Chromium")
def test_the_demo_out_renders_in_a_headless_browser() -> None:
    """What `make demo` wrote, every step present, its page whole in a real browser."""
    out = Path(DEMO_OUT or "")
    report = DemoReport.load(out / "report.json")  # the demo's JSON fits the report's types
    assert [name for name, _ in report.steps()] == [
        "simulate", "reconstruction_quality", "split_inference", "localization", "sensor_filter",
        "network_protection", "shipped_protection", "real_recordings"]
    assert report.shipped_protection is not None and report.shipped_protection.legitimate is not None, \
        report.shipped_protection  # a real protection, not skipped
    images, tables = _render(out.resolve() / "report.html", ARTIFACTS / "demo-report.png")
    # event frame, the shipped run's views, the mechanics' views, faces, trajectory, CDF (+ real ones)
    assert len(images) >= 6 and all(done and width > 100 for done, width, _, _ in images), images
    assert all(under and spread > 1 for _, _, under, spread in images), images  # placed, not blank
    assert tables >= 8
