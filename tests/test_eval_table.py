"""`evtool eval table`: the intervals on inputs with known answers, and the runner end to end on
a small scene (cached by content, a baseline without information localizing worse)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from runtime.errors import EvtoolError
from toolkit.eval.table import Cell, bootstrap_interval, to_markdown


def test_interval_of_certain_outcomes_is_a_point() -> None:
    assert bootstrap_interval([np.ones(30)]) == (1.0, 1.0)
    assert bootstrap_interval([np.zeros(5), np.zeros(9)]) == (0.0, 0.0)


def test_interval_over_queries_matches_the_binomial_width() -> None:
    rng = np.random.default_rng(0)
    g = (rng.random(400) < 0.5).astype(float)
    lo, hi = bootstrap_interval([g])
    half = 1.96 * np.sqrt(g.mean() * (1 - g.mean()) / len(g))  # normal approximation
    assert lo < g.mean() < hi
    assert abs((hi - lo) / 2 - half) < 0.15 * half


def test_interval_over_scenes_carries_their_disagreement() -> None:
    # two scenes that disagree completely: pooled 0.5, but one scene drawn twice is as likely
    # as both, so the interval spans [0, 1]; the query-only view would say 0.5 +- 0.1
    lo, hi = bootstrap_interval([np.ones(50), np.zeros(50)])
    assert lo == 0.0 and hi == 1.0
    lo1, hi1 = bootstrap_interval([np.r_[np.ones(50), np.zeros(50)]])
    assert 0.35 < lo1 < 0.5 < hi1 < 0.65


def test_cell_summary_pools_queries_and_counts_failures() -> None:
    ok = {"status": "ok", "t_err_m": 0.02, "r_err_deg": 1.0}
    far = {"status": "ok", "t_err_m": 0.5, "r_err_deg": 1.0}
    failed = {"status": "pnp failed", "t_err_m": float("inf"), "r_err_deg": float("inf")}
    c = Cell("none", "room", ["a", "b"], [[[ok, ok, far]], [[failed]]])
    s = c.summary()
    assert s["accuracy"] == 0.5 and s["localized"] == 0.75
    assert s["num_queries"] == 4 and s["num_scenes"] == 2
    assert s["per_scene_accuracy"] == [2 / 3, 0.0]
    assert s["t_err_median_m"] == pytest.approx(0.26)
    assert s["num_draws"] == 1 and s["draw_accuracy"] == [0.5]


def test_map_draws_pool_into_the_cell_and_widen_its_interval() -> None:
    """The same queries against two maps of one scene: the cell pools both draws (its queries
    are counted once), reports each draw, and its interval covers the draws' disagreement,
    which a single draw's interval does not (issue 46)."""
    ok = {"status": "ok", "t_err_m": 0.02, "r_err_deg": 1.0}
    far = {"status": "ok", "t_err_m": 0.5, "r_err_deg": 1.0}
    good, bad = [ok] * 40, [ok] * 20 + [far] * 20  # one map localizes all 40, the other half
    s = Cell("none", "room", ["a"], [[good, bad]]).summary()
    assert s["num_queries"] == 40 and s["num_draws"] == 2
    assert s["accuracy"] == 0.75 and s["draw_accuracy"] == [1.0, 0.5]
    lo, hi = s["accuracy_95"]
    assert lo <= 0.55 and hi == 1.0  # both draws twice are as likely as one of each
    one = Cell("none", "room", ["a"], [[good]]).summary()
    assert one["accuracy_95"] == [1.0, 1.0]
    assert "2 maps 0.50–1.00" in _cell_text_of(s)


def _cell_text_of(summary: dict[str, Any]) -> str:
    from toolkit.eval.table import _cell_text

    return _cell_text(summary)


def test_table_caches_its_cells_and_marks_the_small_ones(tmp_path: Path) -> None:
    """The table's runner on rows that need no network (frames, direct integration, a constant
    image): cells with map draws, the small-cell mark, and a second run from the cache."""
    pytest.importorskip("torch")
    from tests.conftest import REPO
    from toolkit.eval import table as eval_table
    from toolkit.eval.table import Network, TableRunner, run_table
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.simulator import preset_config, simulate_scene

    scene = simulate_scene(tmp_path / "room", preset_config("room", duration_s=4.0, width=160,
                                                            height=120, seed=5), txt=False)
    net = load_checkpoint(REPO / "models" / "base-small.safetensors")[0].eval()

    def noise(events: np.ndarray, width: int, height: int) -> np.ndarray:
        return np.full((height, width), 0.5, np.float32)  # no features: its map fails fast

    def runner() -> TableRunner:
        return TableRunner(tmp_path / "work", Network(net), max_reference=12, fraction=0.6,
                           representations={"noise": noise}, map_draws=2)

    eval_table.TABLES["test"] = ("test", ("intensity", "integration", "noise"))
    try:
        r = runner()
        report = run_table([scene], r, ["test"], progress_enabled=False)
        cells = {c["method"]: c for c in report["cells"]}
        assert cells["intensity"]["num_queries"] >= 30 and cells["intensity"]["accuracy"] >= 0.5, cells
        assert cells["intensity"]["num_draws"] == 2 and len(cells["intensity"]["draw_accuracy"]) == 2
        assert 0 < cells["integration"]["num_queries"] < 30, cells  # the event windows of a 4 s scene
        assert cells["noise"]["accuracy"] < cells["intensity"]["accuracy"]
        assert r.built["refs"] == 3 and r.built["maps"] <= 4  # one map per draw and row that maps
        text = to_markdown(report)
        assert "intensity camera" in text and "too few queries*" in text  # issue 46
        r2 = runner()
        again = run_table([scene], r2, ["test"], progress_enabled=False)
        assert r2.built == {"refs": 0, "queries": 0, "maps": 0, "results": 0}
        assert json.dumps(again["cells"]) == json.dumps(report["cells"])
        # the default, auto, leaves a normal room unfiltered (it removes ~2 Hz/pixel): the
        # report says what it measured, and the filter off gives the same cells from the cache
        choice = next(p["denoise"] for p in report["per_scene"] if p["method"] == "integration")
        assert choice["chosen_us"] is None and 0 < choice["removed_hz_per_pixel"] < 3.5, choice
        assert "`auto` chose it (the default" in text and "on in no scene" in text
        r3 = TableRunner(tmp_path / "work", Network(net), max_reference=12, fraction=0.6,
                         representations={"noise": noise}, map_draws=2, denoise=0)
        off = run_table([scene], r3, ["test"], progress_enabled=False)
        assert r3.built == {"refs": 0, "queries": 0, "maps": 0, "results": 0}
        assert json.dumps(off["cells"]) == json.dumps(report["cells"])
        assert "`auto`" not in to_markdown(off) and "`--denoise-ms off`" in to_markdown(off)
    finally:
        del eval_table.TABLES["test"]


@pytest.mark.slow  # bench/denoise_defaults.py runs the table's event rows on held-out scenes
def test_table_end_to_end_on_a_small_scene(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from tests.conftest import REPO
    from toolkit.eval.table import Network, TableRunner, run_table
    from toolkit.models.checkpoint import load_checkpoint
    from toolkit.simulator import preset_config, simulate_scene

    scene = simulate_scene(tmp_path / "room", preset_config("room", duration_s=6.0, width=160,
                                                            height=120, seed=5), txt=False)
    net = load_checkpoint(REPO / "models" / "base-small.safetensors")[0].eval()

    def noise(events: np.ndarray, width: int, height: int) -> np.ndarray:
        # carries no information about the scene: must not localize like the reconstruction
        # (and finds no features, so the map fails fast)
        return np.full((height, width), 0.5, np.float32)

    def runner() -> TableRunner:
        return TableRunner(tmp_path / "work", Network(net), max_reference=20, fraction=0.6,
                           representations={"noise": noise}, map_draws=2)

    from toolkit.eval import table as eval_table

    eval_table.TABLES["test"] = ("test", ("intensity", "none", "sensor", "noise"))
    try:
        r = runner()
        report = run_table([scene], r, ["test", "c"], progress_enabled=False)
        cells = {c["method"]: c for c in report["cells"]}
        assert cells["none"]["num_queries"] >= 6
        assert cells["intensity"]["num_queries"] > cells["none"]["num_queries"]
        assert cells["none"]["accuracy"] >= 0.5, cells["none"]
        assert cells["noise"]["accuracy"] < cells["none"]["accuracy"]
        assert not cells["network"]["available"] and cells["network"]["num_queries"] == 0
        # none and sensor share the references: one map per draw for both (and one per draw
        # for the frames; the noise's attempts build none)
        assert r.built["refs"] == 3 and r.built["maps"] <= 4
        assert cells["none"]["num_draws"] == 2 and len(cells["none"]["draw_accuracy"]) == 2
        text = to_markdown(report)
        assert "not run" in text and "intensity camera" in text
        # a 6 s scene gives a handful of queries: printed, and marked as too few (issue 46)
        assert cells["none"]["num_queries"] < 30 and "too few queries*" in text
        # a second run recomputes nothing and gives the same numbers
        r2 = runner()
        again = run_table([scene], r2, ["test", "c"], progress_enabled=False)
        assert r2.built == {"refs": 0, "queries": 0, "maps": 0, "results": 0}
        assert json.dumps(again["cells"]) == json.dumps(report["cells"])
    finally:
        del eval_table.TABLES["test"]


def _fake_scene(path: Path, preset: str, payload: bytes, **config: Any) -> Path:
    """A scene directory whose yaml holds the preset's settings with ``config`` over them, as
    ``evtool simulate`` writes it (``sensor`` merged into the preset's sensor)."""
    from toolkit.simulator.simulate import PRESETS

    full: dict[str, Any] = {"preset": preset}
    if preset in PRESETS:
        full = json.loads(json.dumps(dataclasses.asdict(PRESETS[preset])))  # tuples: lists
    full["sensor"] = {**full.get("sensor", {}), **config.pop("sensor", {})}
    path.mkdir(parents=True)
    (path / "scene.yaml").write_text(yaml.safe_dump({"config": {**full, **config}}))
    (path / "events.bin").write_bytes(payload)
    return path


def test_runs_are_used_only_on_their_own_room(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from tests.conftest import REPO
    from toolkit.eval.table import Network, TableRunner, runs_by_scene
    from toolkit.models.checkpoint import RUN_CONFIG, load_checkpoint

    a = _fake_scene(tmp_path / "room-a", "room", b"a")
    b = _fake_scene(tmp_path / "room-b", "room", b"b")
    copy = _fake_scene(tmp_path / "elsewhere" / "room-a", "room", b"a")  # a's content, moved

    def run(name: str, scene: Path) -> Path:
        (tmp_path / name).mkdir()
        (tmp_path / name / RUN_CONFIG).write_text(yaml.safe_dump({"scene": str(scene),
                                                                  "retrain": {}}))
        return tmp_path / name

    ra, rcopy = run("run-a", a), run("run-copy", copy)
    assert runs_by_scene([a, b], [ra]) == {a: ra}
    assert runs_by_scene([b, a], [rcopy]) == {a: rcopy}  # matched by content
    with pytest.raises(EvtoolError, match="not among the table's scenes"):
        runs_by_scene([b], [ra])
    with pytest.raises(EvtoolError, match="both runs of"):
        runs_by_scene([a, b], [ra, rcopy])
    (tmp_path / "run-none").mkdir()
    (tmp_path / "run-none" / RUN_CONFIG).write_text(yaml.safe_dump({"retrain": {}}))
    with pytest.raises(EvtoolError, match="names no scene"):
        runs_by_scene([a], [tmp_path / "run-none"])

    net = load_checkpoint(REPO / "models" / "base-small.safetensors")[0].eval()
    r = TableRunner(tmp_path / "work", Network(net), {a: Network(net)})
    assert r.available("network") and r.available("joint", a)
    assert not r.available("network", b) and r.available("none", b)
    with pytest.raises(EvtoolError, match="needs that room's retrain run"):
        r.images(b, "network")
    assert not TableRunner(tmp_path / "work", Network(net)).available("network")


def test_a_scene_at_another_light_level_is_its_own_condition(tmp_path: Path) -> None:
    from toolkit.eval.table import condition_label, scene_condition

    assert scene_condition(_fake_scene(tmp_path / "d1", "dark", b"", illumination=0.1)) == "dark"
    lights_off = _fake_scene(tmp_path / "d2", "dark", b"", illumination=0.01)
    assert scene_condition(lights_off) == "dark@0.01"
    assert scene_condition(_fake_scene(tmp_path / "r", "room", b"", illumination=0.5)) == "room@0.5"
    assert scene_condition(_fake_scene(tmp_path / "r1", "room", b"", illumination=1.0)) == "room"
    assert scene_condition(tmp_path / "no-yaml") == "no-yaml"
    assert condition_label("dark@0.01") == "low light, 0.01 of full light (`dark@0.01`)"
    assert condition_label("fast") == "fast motion (`fast`)"
    # any other setting of the light or the sensors is named too; sizes and seeds are not
    floor = _fake_scene(tmp_path / "d3", "dark", b"", illumination=0.01, seed=4, width=96,
                        sensor={"log_eps": 0.0003, "contrast": 0.25})
    assert scene_condition(floor) == "dark@0.01+log_eps=0.0003"
    assert condition_label("dark@0.01+log_eps=0.0003") == \
        "low light, 0.01 of full light, log_eps 0.0003 (`dark@0.01+log_eps=0.0003`)"
    from toolkit.simulator import preset_config, simulate
    from toolkit.simulator.simulate import write_scene

    real = write_scene(simulate(preset_config("hdr", duration_s=0.1, width=32, height=24)),
                       tmp_path / "hdr")
    assert scene_condition(real) == "hdr"  # a scene's own yaml agrees with its preset
    # a dark scene from before the low-light DVS (no bandwidth or shot-noise settings, 1 Hz of
    # background activity) is not today's dark
    old = yaml.safe_load((_fake_scene(tmp_path / "d4", "dark", b"") / "scene.yaml").read_text())
    for k in ("bandwidth_hz", "shot_noise_hz"):
        del old["config"]["sensor"][k]
    old["config"]["sensor"]["noise_rate_hz"] = 1.0
    (tmp_path / "d4" / "scene.yaml").write_text(yaml.safe_dump(old))
    assert scene_condition(tmp_path / "d4") == \
        "dark+bandwidth_hz=0+noise_rate_hz=1+shot_noise_hz=0"


def test_the_denoise_setting_reaches_every_event_row(tmp_path: Path) -> None:
    """``--denoise-ms`` puts the background-activity filter into every event row's block
    settings (the baselines' too, so they see the same events) and so into the manifest their
    cache keys hash; without it each network keeps its own (a run trained with the filter
    keeps it); off (0) takes it out of a run's too; auto, the public checkpoint's default, decides
    per scene on its events."""
    pytest.importorskip("torch")
    from runtime.device.blocks import BlockSpec
    from runtime.io import Recording, random_recording, write_events
    from toolkit.eval.table import Network, TableRunner
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    net = E2VIDRecurrent(PRESETS["tiny"])
    # two rooms: iid noise at 10 Hz/pixel (the filter removes 6.7 Hz/pixel: auto filters) and
    # at 1 Hz/pixel (removes 0.96: auto does not)
    scenes = {}
    for name, rate in (("noisy", 10.0), ("quiet", 1.0)):
        (tmp_path / name).mkdir()
        ev = random_recording(int(rate * 40 * 30 * 4), 40, 30, seed=1, t_span_us=4_000_000)
        write_events(tmp_path / name / "events.npz", Recording(ev.events, 40, 30))
        scenes[name] = tmp_path / name
    wm = np.zeros((5, 4, 4), np.float32)
    rows = ("none", "sensor", "network", "joint", "binary", "timestamp")
    # (setting, the run's own, the public rows' dt, the run's rows' dt, room): None is the
    # default, auto for the public checkpoint and the baselines, a run's own for its rows
    cases = ((5000, None, 5000, 5000, "noisy"), (None, 3000, 5000, 3000, "noisy"),
             (None, None, 5000, None, "noisy"), (None, 3000, None, 3000, "quiet"),
             (0, 3000, None, None, "noisy"),
             ("auto", 3000, 5000, 5000, "noisy"), ("auto", 3000, None, None, "quiet"))
    for denoise, run_denoise, expect_public, expect_run, name in cases:
        scene = scenes[name]
        r = TableRunner(tmp_path / "work", Network(net),
                        {scene: Network(net, wm, BlockSpec(denoise_us=run_denoise))},
                        denoise=denoise)
        for m in rows:
            ei, _ = r._event_images(m, scene)
            private = m in ("network", "joint")
            want = expect_run if private else expect_public
            got = ei.spec.denoise_us if ei.spec is not None else None
            assert got == want, (m, denoise, name)
            assert ei.spec is None or ("denoise" in ei.spec.to_manifest()) == (want is not None)
        choice = r.denoise_choice(scene, "none")
        assert (choice is not None) == (denoise in ("auto", None))
        if choice is not None:
            assert choice["chosen_us"] == expect_public and choice["removed_hz_per_pixel"] > 0
        assert r.denoise_choice(scene, "intensity") is None
        assert (r.denoise_choice(scene, "network") is not None) == (denoise == "auto")
    assert "denoise" not in BlockSpec().to_manifest()  # the old rows' cache keys are unchanged
