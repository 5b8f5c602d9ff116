"""The audits' settings and results as types: the sensor audit's settings checked when made, the
command's options derived from their fields, and each result's JSON read back as the same result
(the audits' own runs are in tests/test_audit.py and tests/test_identity.py)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import pytest
import typer
from typer.testing import CliRunner

from runtime.device.filter import default_filter
from runtime.errors import EvtoolError
from toolkit.audit.results import (
    ROW_HEADER,
    Gallery,
    IdentityScores,
    IdentitySettings,
    SensorAuditResult,
    SensorRow,
    StrangerBaseline,
)
from toolkit.audit.sensor_config import SensorAuditConfig, Variant
from toolkit.cli.common import config_options, given_options
from toolkit.config import cli_option
from toolkit.eval.results import MapSummary
from toolkit.records import RecordError


@pytest.mark.parametrize("bad", [dict(fraction=1.0), dict(fraction=0.0), dict(unroll=0),
                                 dict(window_events=0), dict(max_blocks=0)])
def test_bad_settings_are_refused_when_made(bad: dict[str, Any]) -> None:
    with pytest.raises(EvtoolError, match=next(iter(bad)).split("_")[0]):
        SensorAuditConfig(**bad)


def test_settings_hold_paths_and_a_tuple_of_variants() -> None:
    cfg = SensorAuditConfig(variants=[Variant("no filter", None)], labels="faces.txt",  # type: ignore[arg-type]
                            gallery="photos")  # type: ignore[arg-type]
    assert cfg.labels == Path("faces.txt") and cfg.gallery == Path("photos") and cfg.map_scene is None
    assert cfg.variants == (Variant("no filter", None),)
    hash(dataclasses.replace(cfg, variants=()))  # frozen all the way down


@dataclass(frozen=True)
class _Settings:
    flag: bool = field(default=True, metadata=cli_option("On or off.", flag="--flag/--no-flag"))
    where: Path | None = field(default=None, metadata=cli_option("A path."))
    count: int = field(default=3, metadata=cli_option("How many.", min=1))
    hidden: float = 0.5  # no option


def test_the_options_come_from_the_fields() -> None:
    """A bool field is a --on/--off pair, a Path a path, a bound is kept; an option not given
    is None (the field's default stands), and a field without metadata has no option."""
    app = typer.Typer()
    seen: list[_Settings] = []

    @app.command()
    @config_options(_Settings)
    def cmd(name: Annotated[str, typer.Argument()], **settings: Any) -> None:
        seen.append(_Settings(**given_options(**settings)))

    runner = CliRunner()
    assert runner.invoke(app, ["x"]).exit_code == 0
    assert runner.invoke(app, ["x", "--no-flag", "--where", "a/b", "--count", "7"]).exit_code == 0
    assert runner.invoke(app, ["x", "--flag"]).exit_code == 0
    assert seen == [_Settings(), _Settings(flag=False, where=Path("a/b"), count=7), _Settings(flag=True)]
    assert isinstance(seen[1].where, Path)
    assert runner.invoke(app, ["x", "--count", "0"]).exit_code == 2  # the bound
    assert runner.invoke(app, ["x", "--hidden", "1"]).exit_code == 2  # no such option

    @dataclass(frozen=True)
    class OneSided:
        on: bool = field(default=False, metadata=cli_option("x"))

    with pytest.raises(TypeError, match="--on/--off"):
        config_options(OneSided)(lambda **kw: None)


def test_audit_sensor_takes_its_settings_options() -> None:
    from toolkit.cli import app

    out = CliRunner().invoke(app, ["audit", "sensor", "--help"], env={"COLUMNS": "200"})
    assert out.exit_code == 0, out.output
    for flag in ("--no-localize", "--labels", "--unroll", "--window-events", "--gallery", "--map-scene"):
        assert flag in out.output, flag


def _result(localized: bool) -> SensorAuditResult:
    ident = IdentityScores(faces=4, same_share=0.25, distance_median=0.71, reid_share=0.0,
                           reid_share_unfiltered=0.5)
    loc = dict(num_queries=10, num_localized=9, t_err_median_m=0.02, r_err_median_deg=0.3,
               accuracy=0.9) if localized else {}
    rows = [SensorRow("no filter", None, face_blocks=3, sharpness_ratio=1.0, ssim_face=1.0, ssim_bg=1.0,
                      psnr_face=float("inf"), psnr_bg=float("inf"), **loc),  # type: ignore[arg-type]
            SensorRow("default", default_filter(), face_blocks=3, sharpness_ratio=0.4, ssim_face=0.5,
                      ssim_bg=0.97, psnr_face=20.0, psnr_bg=35.0, faces_detected=0.0,
                      faces_detected_on_mask=0.0, identity=ident, mask_cover=0.05, ssim_image=0.96,
                      **loc)]  # type: ignore[arg-type]
    amap = MapSummary(80, 80, 1200, 1.01, 80, 0.01, 0.03, 0.2, 0.5, [[0.0, 1.0, 2.0]]) if localized else None
    return SensorAuditResult(
        scene="s", map_scene="s" if localized else None, labels=None, unroll=10, window_events=None,
        blocks=5, face_blocks=3, min_face_pixels=150, face_detector="dlib HOG (upsample 1)",
        identity=IdentitySettings("dlib", 0.6, StrangerBaseline(21, 0.05, 0.8, 7),
                                  IdentityScores(faces=4, same_share=0.5, distance_median=0.55),
                                  Gallery("photos", 7)),
        map=amap, rows=rows, seconds=1.5)


@pytest.mark.parametrize("localized", [True, False])
def test_the_result_reads_back_from_what_it_wrote(localized: bool, tmp_path: Path) -> None:
    res = _result(localized)
    path = tmp_path / "audit_sensor.json"
    path.write_text(json.dumps(res.to_json(), indent=2))
    back = SensorAuditResult.read(path)
    assert back == res and isinstance(back.rows[1].filter, type(default_filter()))
    data = json.loads(path.read_text())
    # a row has the columns it measured: no localization keys without localization
    assert ("accuracy" in data["rows"][0]) is localized and (data["map"] is None) is not localized
    assert "reid_share" in data["rows"][1]["identity"] and "identity" not in data["rows"][0]


def test_a_result_that_drifted_is_refused(tmp_path: Path) -> None:
    data = _result(True).to_json()
    data["rows"][1]["accuracy"] = "high"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(EvtoolError, match=r"rows\[1\]\.accuracy"):
        SensorAuditResult.read(path)
    data["rows"][1]["accuracy"] = 0.9
    data["rows"][1]["filter"]["no_such_setting"] = 1
    with pytest.raises(RecordError, match="no_such_setting"):
        SensorAuditResult.from_json(data)


def test_the_table_says_what_each_row_measured() -> None:
    loc, plain = _result(True), _result(False)
    assert all(len(r) == len(ROW_HEADER) for r in loc.table())
    filtered = loc.table()[1]
    assert filtered[1] == "0.90 (9/10)" and filtered[2] == "0.020 / 0.30"
    assert filtered[3] == "0.40" and filtered[6] == "0 (0), nan"
    assert filtered[7] == "25% of 4 (d 0.71); re-id 0% (unfilt. 50%)"
    assert plain.table()[1][1:3] == ["-", "-"] and plain.table()[0][7] == "-"
    assert plain.table()[0][6] == "- (pip install '.[audit]')"  # faces, no detector ran
    assert "21 pairs of different people: 5% 'the same'" in (loc.identity_text() or "")
    with pytest.raises(KeyError):
        loc.row("no such variant")


def test_the_shipped_network_audit_reads_as_its_type_and_writes_the_same() -> None:
    """The demo run's audit.json (a real ``audit network`` output) through NetworkAuditResult and
    back: the same JSON (its one hand-set null, the vanilla row's attacker, aside), the same
    verdicts, and the table and notes the command prints from it."""
    from tests.conftest import REPO
    from toolkit.audit.results import NetworkAuditResult

    path = REPO / "models" / "demo-room-private" / "audit.json"
    res = NetworkAuditResult.read(path)
    raw = json.loads(path.read_text())
    raw["rows"] = [{k: v for k, v in r.items() if k != "attacker" or v is not None} for r in raw["rows"]]
    written = json.loads(json.dumps(res.to_json()))
    assert json.dumps(written, sort_keys=True) == json.dumps(raw, sort_keys=True)
    assert res.attack.attacks == ("swap", "reverse") and res.attack.reference_fraction is None
    full = res.rows[1]
    assert full.row == "full" and full.swap is not None and full.swap.best.startswith("swap@")
    assert full.swap.mean_mae is not None and full.reverse is not None and full.reverse.mean_mae is None
    table = res.table()
    assert table[0][0] == "constant image" and table[2][4] == "not run"  # no inversion in this audit
    assert table[2][5] == full.swap.text() and table[2][7] == ("yes" if full.effective else "no")
    assert any("fresh watermark draw" in n for n in full.notes())
