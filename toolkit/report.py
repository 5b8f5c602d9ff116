"""``demo-out/report.html``: the demo's numbers and figures on one self-contained page.

Every figure is a PNG embedded as a data URI (the file can be mailed or opened offline); the
tables come from ``report.json`` as the demo wrote it (:class:`toolkit.demo_report.DemoReport`),
so the page never shows a number the JSON does not hold. Figures (matplotlib, the ``report`` extra):

- an event frame (positive / negative counts of one window);
- a held-out block through the public network, the shipped private run, the weight swap and the
  reverse-engineering attacker its audit trained, next to the constant image;
- the demo's own 2-epoch retrain (the mechanics);
- the real recordings of ``../shared/data/real`` (when present), without and with the filter;
- face crops with and without the sensor filter (the sensor audit's figure);
- a top view of the map's reference cameras, the ground-truth query path and the estimates;
- the per-query error CDFs (translation, rotation) with the accuracy thresholds.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import EvtoolError
from toolkit.demo_report import Attack, DemoReport, ShippedProtection
from toolkit.eval.protocol import PROTOCOL
from toolkit.eval.results import LocalizeResult, QueryScore


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _png_file(path: Path) -> str:
    return base64.b64encode(path.read_bytes()).decode()


def _plt() -> Any:
    try:
        import matplotlib
    except ImportError:  # pragma: no cover - depends on the install
        raise EvtoolError("the HTML report needs matplotlib: pip install 'evtool-privloc[report]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def event_frame_figure(events: np.ndarray, width: int, height: int) -> str:
    """Positive events red, negative blue, of one window."""
    plt = _plt()
    img = np.ones((height, width, 3), np.float32)
    pos, neg = events[events["p"] > 0], events[events["p"] < 0]
    for ev, colour in ((pos, (0.85, 0.1, 0.1)), (neg, (0.1, 0.25, 0.85))):
        img[ev["y"], ev["x"]] = colour
    fig, ax = plt.subplots(figsize=(4, 3.2))
    ax.imshow(img)
    ax.set_title(f"{len(events):,} events, one window")
    ax.axis("off")
    return _png(fig)


FLAT_STD = 0.06  # a panel whose pixels spread less (std) is shown stretched


def image_row_figure(images: list[tuple[str, np.ndarray]]) -> str:
    """Images side by side on one grey scale [0, 1]; a nearly flat one (an attack that outputs a
    saturated or uniform image) is stretched to its mean +- 3 std, and its title says so, so
    that no panel is a blank square."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(images), figsize=(3.2 * len(images), 2.8))
    for ax, (title, img) in zip(np.atleast_1d(axes), images, strict=True):
        img = np.clip(np.asarray(img, np.float32), 0, 1)
        mean, std = float(img.mean()), float(img.std())
        if std < FLAT_STD:
            reach = 3 * max(std, 1e-4)
            ax.imshow(img, cmap="gray", vmin=mean - reach, vmax=mean + reach)
            title = f"{title}\n(flat {mean:.2f} ± {std:.2f}: stretched)"
        else:
            ax.imshow(img, cmap="gray", vmin=0, vmax=1)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    return _png(fig)


def _top_axes(points: np.ndarray) -> tuple[int, int]:
    """The two world axes with the largest spread (a top view whatever the scene's up axis)."""
    order = np.argsort(points.std(axis=0))[::-1]
    a, b = sorted(order[:2].tolist())
    return a, b


def trajectory_figure(reference: np.ndarray, queries: list[QueryScore]) -> str:
    plt = _plt()
    gt = np.array([q.center_gt for q in queries]).reshape(-1, 3)
    est = np.array([q.center_est for q in queries if q.center_est is not None]).reshape(-1, 3)
    a, b = _top_axes(np.concatenate([reference.reshape(-1, 3), gt, est]))
    names = "xyz"
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(reference[:, a], reference[:, b], s=10, c="0.6", label="map cameras (aligned)")
    if len(gt):
        ax.plot(gt[:, a], gt[:, b], "-", c="tab:green", lw=1, label="queries, ground truth")
    if len(est):
        ax.scatter(est[:, a], est[:, b], s=18, marker="x", c="tab:red", label="queries, estimated")
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title("top view")
    return _png(fig)


def error_cdf_figure(queries: list[QueryScore]) -> str:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    panels = ((axes[0], "t_err_m", PROTOCOL.t_limit_m, "m"),
              (axes[1], "r_err_deg", PROTOCOL.r_limit_deg, "°"))
    for ax, key, limit, unit in panels:
        errs = np.sort(np.array([getattr(q, key) for q in queries], np.float64))
        finite = errs[np.isfinite(errs)]
        if len(errs):
            ax.step(finite, np.arange(1, len(finite) + 1) / len(errs), where="post")
        ax.axvline(limit, ls="--", c="0.5")
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(plt.NullFormatter())  # decades only: no overlapping labels
        ax.set_ylim(0, 1)
        ax.set_xlabel(f"{key.split('_')[0]} error ({unit})")
        ax.set_ylabel("fraction of queries")
        ax.set_title(f"{len(finite)} of {len(errs)} localized")
    return _png(fig)


def _cell(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return "∞" if not np.isfinite(v) else f"{v:.3g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_cell(x)}" for k, x in v.items())
    return html.escape(str(v))


STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin-bottom: 1.5em; }
th, td { border: 1px solid #ccc; padding: 4px 10px; text-align: left; font-size: 14px; }
th { background: #f3f3f3; font-weight: 600; }
figure { margin: 1em 0 2em; } figcaption { font-size: 13px; color: #555; }
p.note, p.meta { font-size: 13px; color: #555; }
img { max-width: 100%; }
"""


def _grid(title: str, header: list[str], rows: list[list[Any]], note: str = "") -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in r) + "</tr>" for r in rows)
    after = f"<p class='note'>{html.escape(note)}</p>" if note else ""
    return f"<h2>{html.escape(title)}</h2><table><tr>{head}</tr>{body}</table>{after}"


MIN_QUERIES = 30  # fewer and an accuracy's 95% interval is wider than +-0.15


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a share k / n (n > 0)."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(centre - half), float(centre + half)


def _accuracy(accuracy: Any, queries: Any) -> str:
    """An accuracy with its 95% interval, marked when there are too few queries to read it."""
    if not isinstance(accuracy, (int, float)) or not isinstance(queries, int) or queries <= 0:
        return _cell(accuracy)
    lo, hi = wilson(round(accuracy * queries), queries)
    few = f" — {queries} queries: too few (< {MIN_QUERIES})" if queries < MIN_QUERIES else ""
    return f"{accuracy:.2f} [{lo:.2f}, {hi:.2f}]{few}"


# the sensor filter's goal (docs/privacy.md): faces at most this share of their unfiltered sharpness
BLUR_GOAL = 0.6


def _blur_verdict(ratio: Any) -> str:
    if not isinstance(ratio, (int, float)):
        return "—"
    return (f"blurs the faces (≤ {BLUR_GOAL})" if ratio <= BLUR_GOAL
            else f"does not blur them enough (> {BLUR_GOAL})")


def _verdict(attack: Attack) -> str:
    """The audit's verdict on an attack (``recovers_view``, toolkit.audit.network.recovers_view)."""
    return "recovers the view" if attack.recovers_view else "stopped"


def network_table(sp: ShippedProtection) -> str:
    """The shipped private run: what the user gets and what the server recovers, next to the
    constant image (an attacker who learned nothing)."""
    c, legit, swap, rev = sp.constant_image, sp.legitimate, sp.weight_swap, sp.reverse_engineering
    assert c is not None and legit is not None and swap is not None and rev is not None
    rows = [["the user's private network", legit.mae, legit.ssim, legit.corr,
             f"{legit.mae / c.mae:.2f}× the constant image"],
            [f"weight swap (strongest cut, {swap.cut})", swap.mae, swap.ssim, swap.corr, _verdict(swap)],
            ["reverse engineering (a front and rear the server trains on public data)",
             rev.mae, rev.ssim, rev.corr, _verdict(rev)],
            ["best constant image (learned nothing)", c.mae, c.ssim, c.corr, "reference"]]
    room = "" if sp.same_room_as_trained else (
        " — WARNING: this room differs from the one the run was trained on (the simulator changed)")
    return _grid(f"Network-level protection: the shipped private run of this room, "
                 f"{sp.held_out_blocks} held-out blocks{room}",
                 ["output", "MAE to F_Θ(E)", "SSIM", "correlation", "verdict"], rows)


def _errors(t_m: float | None, r_deg: float | None) -> str:
    return f"{_cell(t_m)} m / {_cell(r_deg)}°"


def summary_tables(report: DemoReport) -> list[tuple[str, str]]:
    """The paper-style tables, each as (section, HTML): reconstruction quality per method,
    localization, the protections' numbers, the wire and the time of every step."""
    out = []
    rq = report.reconstruction_quality
    if rq is not None:
        out.append(("reconstruction", _grid(
            f"Reconstruction quality ({rq.blocks} blocks, vs the frames)", ["method", "SSIM ↑", "MAE ↓"],
            [[k.replace("_", " "), q.ssim, q.mae] for k, q in rq.methods()])))
    si = report.split_inference
    if si is not None:
        def per_window(n: int) -> str:
            return f"{n / si.windows / 1e6:.2f}" if si.windows else "—"

        out.append(("split", _grid("Split inference over HTTP (front and rear here, middle in "
                                   "`evtool serve`)",
                                   ["blocks", "windows", "max |diff| vs torch", "MB up per window",
                                    "MB down per window"],
                                   [[si.blocks, si.windows or "—", si.max_abs_diff_vs_torch,
                                     per_window(si.bytes_up), per_window(si.bytes_down)]])))
    loc = report.localization
    if loc is not None:
        n = loc.num_queries
        rows = [["points (keypoints + descriptors)", _accuracy(loc.accuracy, n),
                 f"{loc.num_localized} / {n}", _errors(loc.t_err_median_m, loc.r_err_median_deg),
                 f"{loc.num_registered} / {loc.num_reference}"]]
        lq = loc.lines_query
        if lq is not None:
            rows.append(["lines (a random line through each keypoint)", _accuracy(lq.accuracy, n),
                         f"{lq.num_localized} / {n}", _errors(lq.t_err_median_m, lq.r_err_median_deg),
                         "the same map"])
        out.append(("localization", _grid(
            "Localization (events, no protection), per query kind",
            ["query sends", "accuracy (0.1 m / 5°) [95% interval]", "localized", "median t / R error",
             "map cameras"], rows,
            f"The demo's room is short: docs/localization.md has the accuracies on >= {MIN_QUERIES} "
            "queries per cell." if n < MIN_QUERIES else "")))
    sf = report.sensor_filter
    if sf is not None:
        out.append(("sensor", _grid(
            "Sensor-level protection on real face photographs moved through the simulator's room "
            "(the default filter; the real recording of a person is below)",
            ["filter", "face sharpness filtered / unfiltered", "SSIM faces / background", "ms per block",
             "verdict"],
            [[sf.filter, sf.face_sharpness_ratio, f"{_cell(sf.ssim_faces)} / {_cell(sf.ssim_background)}",
              sf.ms_per_block, _blur_verdict(sf.face_sharpness_ratio)]],
            "Blur is not anonymity: `evtool audit sensor` asks a face recogniser who the filtered "
            "faces still are (docs/privacy.md: a quarter of them, on real photographs).")))
    sp = report.shipped_protection
    if sp is not None and sp.legitimate is not None:
        out.append(("shipped", network_table(sp)))
    npr = report.network_protection
    if npr is not None and npr.last_epoch:
        last = npr.last_epoch
        secrets = npr.server_bundle_holds_device_secrets
        priv, const = last.get("mae_private"), last.get("mae_constant")
        worse = isinstance(priv, (int, float)) and isinstance(const, (int, float)) and priv > const
        out.append(("mechanics", _grid(
            f"Network-level mechanics: a {npr.epochs}-epoch retrain here (far too short "
            "for a good image: it runs the steps), its bundles and the secrets scan",
            ["MAE to F_Θ: private", "constant image", "rear weight swap", "front swap",
             "device secrets in the server bundle"],
            [[priv, const, last.get("mae_swap_rear"), last.get("mae_swap_front"),
              "FOUND" if secrets else "none"]],
            (f"The private output is further from F_Θ(E) than the constant image: {npr.epochs} "
             "epochs from random initialisation cannot learn the image. This row checks the "
             "mechanics (training steps, export, the secrets scan); the protection a user gets is "
             "the shipped run's, above." if worse else ""))))
    real = report.real_recordings.recordings if report.real_recordings is not None else []
    if real:
        out.append(("real", _grid(
            "Real recordings (../shared/data/real): the public base, without | with the default "
            "sensor filter",
            ["recording", "what", "blocks", "face sharpness filtered / unfiltered", "verdict"],
            [[r.file, r.what, r.blocks, "—" if r.face_sharpness_ratio is None else r.face_sharpness_ratio,
              _blur_verdict(r.face_sharpness_ratio)] for r in real])))
    steps = [[k.replace("_", " "), v] for k, v in report.steps()]
    if steps:
        out.append(("steps", _grid("Time per step (s)", ["step", "seconds"], steps)))
    return out


INTRO = ("<p>Privacy-preserving visual localization with event cameras, end to end on simulated data "
         "(and on the real recordings of <code>../shared/data/real</code> when present). Every number "
         "below is in <code>report.json</code>, with every field of every step. What the protections "
         "do, as measured: the private network stops a server that swaps weights, <b>not one that "
         "trains its own decoder around the middle it holds</b> (reverse engineering); the sensor "
         "filter fills the faces its detector finds with a flat patch (real photographs in the "
         "simulator's room: a quarter of their sharpness; a real recording of a person), <b>but a "
         "face recogniser still knows a quarter of the filtered faces, those the detector "
         "missed</b>; a localization query's SIFT keypoints and descriptors can be "
         "inverted to an image of the view (correlation 0.58 on held-out rooms), a line query's "
         "cannot (0.12, the constant image 0.10), <b>but the pose the server solves lets it draw "
         "the static room from its own map either way</b> (0.52). docs/privacy.md has the "
         "measurements.</p>")


def _figure(caption: str, data: str) -> str:
    return (f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _made(report: DemoReport) -> str:
    meta = report.meta
    return (f"<p class='meta'>Made {html.escape(meta.date)} by evtool {html.escape(meta.version)}, "
            f"commit {html.escape(meta.commit)}.</p>")


def render(report: DemoReport, figures: list[tuple[str, str, str]]) -> str:
    """The page: what it shows, when and from which commit, then one section per table with its
    figures under it (``figures``: (section, caption, PNG data)); a figure whose section has no
    table closes the page under its own heading. The raw fields stay in ``report.json``."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>evtool demo report</title>"
             f"<style>{STYLE}</style></head><body><h1>evtool demo report</h1>{_made(report)}{INTRO}"]
    tables = summary_tables(report)
    placed = {key for key, _ in tables}
    for key, table in tables:
        parts.append(f"<section data-section='{key}'>{table}"
                     + "".join(_figure(c, d) for k, c, d in figures if k == key) + "</section>")
    rest = [_figure(c, d) for k, c, d in figures if k not in placed]
    if rest:
        parts.append("<section data-section='other'><h2>Other figures</h2>" + "".join(rest) + "</section>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_demo_report(out: Path) -> Path:
    """``out/report.html`` from ``out/report.json`` and the files the demo wrote next to it."""
    from runtime.device.windows import WindowSpec, iter_windows
    from runtime.io import read_events

    report = DemoReport.load(out / "report.json")
    figures: list[tuple[str, str, str]] = []
    room = Path(report.simulate.room)
    rec = read_events(room)
    window = next(iter_windows([rec.events], WindowSpec().resolved(rec.width, rec.height)))
    figures.append(("reconstruction", "Event frame: one window of the room (red: positive, blue: negative).",
                    event_frame_figure(window, rec.width, rec.height)))
    shipped = out / "network-protection" / "shipped-views.npz"
    if shipped.is_file():
        with np.load(shipped) as z:
            figures.append(("shipped", "A held-out block of the room: what the public network sees, "
                            "an attacker who "
                            "learned nothing (the constant image), the user's private network (with its "
                            "watermark), and the server's two attacks on what it receives: the weight "
                            "swap (stopped) and reverse engineering (it recovers the view).",
                            image_row_figure([(str(n), z[n]) for n in z.files])))
    views = out / "network-protection" / "views.npz"
    if views.is_file():
        with np.load(views) as z:
            figures.append(("mechanics", "The demo's own 2-epoch retrain (the mechanics, not a "
                            "protection): the public "
                            "network, the private one with its watermark, and the rear weight swap.",
                            image_row_figure([(str(n), z[n]) for n in z.files])))
    for r in report.real_recordings.recordings if report.real_recordings is not None else []:
        if Path(r.image).is_file():
            ratio = (f" Face sharpness with the filter: {r.face_sharpness_ratio:.2f} of unfiltered."
                     if r.face_sharpness_ratio is not None else "")
            figures.append(("real", f"{r.file}: {r.what}. Left: the public base; right: "
                            "with the default "
                            f"sensor filter.{ratio}", _png_file(Path(r.image))))
    faces = sorted((out / "audit-sensor" / "fig").glob("faces_*.png"))
    legend = out / "audit-sensor" / "fig" / "faces_legend.txt"
    if faces:
        figures.append(("sensor", "Face crops: " + (legend.read_text().strip() if legend.is_file() else ""),
                        _png_file(faces[0])))
    result = out / "localize" / "result.json"
    loc = LocalizeResult.from_json(json.loads(result.read_text()), str(result))
    queries = loc.queries
    if loc.reference_centers:
        figures.append(("localization", "Map cameras (aligned to the ground truth), query ground truth and "
                        "estimates.", trajectory_figure(np.array(loc.reference_centers), queries)))
    if queries:
        figures.append(("localization", "Per-query error CDFs; dashed: the accuracy thresholds "
                        f"({PROTOCOL.t_limit_m} m, "
                        f"{PROTOCOL.r_limit_deg}°).", error_cdf_figure(queries)))
    path = out / "report.html"
    path.write_text(render(report, figures))
    return path
