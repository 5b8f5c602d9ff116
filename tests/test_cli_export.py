from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("torch")

from typer.testing import CliRunner  # noqa: E402

from runtime.bundle import load_bundle  # noqa: E402
from toolkit.cli import app  # noqa: E402


def test_plan_json_counts_from_graphs() -> None:
    r = CliRunner().invoke(app, ["plan", "--preset", "tiny", "--size", "64x48", "--json"])
    assert r.exit_code == 0, r.output
    answer = json.loads(r.stdout)
    rows = {(x["k"], x["j"]): x for x in answer["splits"]}
    paper = rows[(2, 2)]
    assert paper["device_states"] == [] and len(paper["server_states"]) == 6
    assert paper["device_skips"] == ["head"]
    full = paper["full_macs_window"]
    assert paper["device_macs_window"] + paper["server_macs_window"] + 0 <= full
    # head conv of the tiny net: 64x48 pixels x 8 out x (5 in x 5 x 5) MACs
    assert rows[(1, 1)]["device_macs_window"] == 64 * 48 * 8 * 5 * 25
    assert paper["up_bytes_fp16"] == 2 * 16 * 24 * 32  # enc0.conv output, fp16
    assert (0, 0) in rows and (2, 0) not in rows  # invalid splits are not candidates
    # the configurations: a query's network compute on the device, from the same graphs at the
    # query's 2 windows
    confs = {c["configuration"]: c for c in answer["configurations"]}
    two = CliRunner().invoke(app, ["plan", "--preset", "tiny", "--size", "64x48", "--unroll", "2", "--json"])
    at2 = {(x["k"], x["j"]): x for x in json.loads(two.stdout)["splits"]}
    assert confs["no protection"]["device_macs_query"] == 0
    assert confs["private split (the paper)"]["device_macs_query"] == at2[(2, 2)]["device_macs_block"]
    assert confs["private split (the paper)"]["up_bytes_query"] == 2 * paper["up_bytes_fp16"]
    assert confs["all on the device, lines"]["device_macs_query"] == 2 * full
    assert confs["all on the device, lines"]["up_bytes_query"] == 0
    # the filter sees the block's 10 windows, the network reconstructs the last 2
    assert confs["sensor filter"]["windows"] == 2 and confs["sensor filter"]["filter_windows"] == 10
    assert confs["sensor filter"]["device_macs_query"] == at2[(2, 2)]["device_macs_block"]


def test_plan_fits_80_columns() -> None:
    r = CliRunner().invoke(app, ["plan", "--preset", "tiny", "--size", "64x48"], env={"COLUMNS": "80"})
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert max(len(line) for line in lines) <= 80 and "…" not in r.output
    for name in ("no protection", "sensor filter", "private split", "all on the device"):
        assert name in r.output
    assert "server sees" in r.output and "enc0.conv" in r.output  # the split table's last column


def test_export_command(tmp_path: Path) -> None:
    from toolkit.models.checkpoint import save_checkpoint
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    ck = save_checkpoint(E2VIDRecurrent(PRESETS["tiny"]), tmp_path / "m.safetensors")
    r = CliRunner().invoke(app, ["export", str(ck), "--device-bundle", str(tmp_path / "dev"),
                                 "--server-bundle", str(tmp_path / "srv"), "--size", "64x48",
                                 "--codec", "int8", "--split", "2,2"])
    assert r.exit_code == 0, r.output
    assert load_bundle(tmp_path / "dev").codec == "int8"
    assert load_bundle(tmp_path / "srv", kind="server").manifest["split"]["k"] == 2
    bad = CliRunner().invoke(app, ["export", str(ck), "--device-bundle", str(tmp_path / "d"),
                                   "--server-bundle", str(tmp_path / "s"), "--split", "2,4",
                                   "--size", "64x48"])
    assert bad.exit_code != 0 and "first rear layer" in str(bad.exception)


def test_export_carries_the_background_activity_filter_to_the_device(tmp_path: Path) -> None:
    from runtime.device.blocks import BlockSpec
    from toolkit.models.checkpoint import save_checkpoint
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    ck = save_checkpoint(E2VIDRecurrent(PRESETS["tiny"]), tmp_path / "m.safetensors")
    args = ["export", str(ck), "--device-bundle", str(tmp_path / "dev"), "--server-bundle",
            str(tmp_path / "srv"), "--size", "64x48", "--codec", "fp32"]
    r = CliRunner().invoke(app, [*args, "--denoise-ms", "5"])
    assert r.exit_code == 0, r.output
    assert BlockSpec.from_manifest(load_bundle(tmp_path / "dev").manifest).denoise_us == 5000
    off = CliRunner().invoke(app, [*args, "--denoise-ms", "off", "--overwrite"])
    assert off.exit_code == 0, off.output
    assert BlockSpec.from_manifest(load_bundle(tmp_path / "dev").manifest).denoise_us is None
    for value in ("0.0", "-1", "soon", "nan"):
        bad = CliRunner().invoke(app, [*args, "--denoise-ms", value, "--overwrite"])
        assert bad.exit_code == 2 and "--denoise-ms" in bad.output, value
    auto = CliRunner().invoke(app, [*args, "--denoise-ms", "auto", "--overwrite"])
    assert auto.exit_code != 0 and "decided on the room's events" in str(auto.exception)


def test_export_int8_middle_is_calibrated_on_the_given_recording(tmp_path: Path) -> None:
    import numpy as np

    from runtime.io import EVENT_DTYPE, Recording, write_events
    from toolkit.models.checkpoint import save_checkpoint
    from toolkit.models.e2vid import PRESETS, E2VIDRecurrent

    ck = save_checkpoint(E2VIDRecurrent(PRESETS["tiny"]), tmp_path / "m.safetensors")
    rng = np.random.default_rng(0)
    ev = np.zeros(40_000, EVENT_DTYPE)  # 3 blocks of 10 windows of 0.35 * 64 * 48 events
    ev["t"] = np.arange(len(ev)) * 10
    ev["x"], ev["y"] = rng.integers(0, 64, len(ev)), rng.integers(0, 48, len(ev))
    ev["p"] = rng.integers(0, 2, len(ev))
    rec = write_events(tmp_path / "room.npz", Recording(ev, 64, 48))
    args = ["export", str(ck), "--device-bundle", str(tmp_path / "dev"), "--server-bundle",
            str(tmp_path / "srv"), "--size", "64x48", "--middle-precision", "int8"]
    bad = CliRunner().invoke(app, args)
    assert bad.exit_code != 0 and "--calibration" in str(bad.exception)
    short = write_events(tmp_path / "short.npz", Recording(ev[:5000], 64, 48))
    bad = CliRunner().invoke(app, [*args, "--calibration", str(short)])
    assert bad.exit_code != 0 and "fewer than one block" in str(bad.exception)
    r = CliRunner().invoke(app, [*args, "--calibration", str(rec)])
    assert r.exit_code == 0, r.output
    assert load_bundle(tmp_path / "srv", kind="server").manifest["middle_precision"] == "int8"
    bad = CliRunner().invoke(app, [*args[:-2], "--calibration", str(rec), "--overwrite"])
    assert bad.exit_code != 0 and "int8" in str(bad.exception)
