"""``evtool audit frontier`` and ``evtool plan --audit``: the public base split at each (k, j)
with noise on the sent features, scored against F_Θ(E) and the constant image."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from runtime.errors import EvtoolError  # noqa: E402

BASE = Path(__file__).resolve().parents[1] / "models" / "base-small.safetensors"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from toolkit.simulator import preset_config, simulate_scene

    tmp = tmp_path_factory.mktemp("frontier")
    return {"room": simulate_scene(tmp / "room", preset_config("room", duration_s=2.0, width=64, height=48,
                                                               seed=31), txt=False),
            "public": simulate_scene(tmp / "public", preset_config("room", duration_s=1.0, width=64,
                                                                   height=48, seed=32), txt=False),
            "tmp": tmp}


@pytest.fixture(scope="module")
def result(scenes: dict[str, Path]) -> dict:
    from toolkit.audit.frontier import FrontierConfig, frontier
    from toolkit.models.checkpoint import load_checkpoint

    base = load_checkpoint(BASE)[0].eval()
    for p in base.parameters():
        p.requires_grad_(False)
    cfg = FrontierConfig(splits=((1, 2), (2, 2)), sigmas=(0.0, 4.0), rear_steps=3, crop=32, windows=4,
                         held_out_blocks=2)
    partial: list[dict] = []
    res = frontier(scenes["room"], [scenes["public"]], base, cfg, show_progress=False,
                   on_cell=lambda r: partial.append(json.loads(json.dumps(r))))
    # every finished cell is handed out at once (the CLI writes it to --json: an interrupted
    # run keeps its cells), the last one being the whole result
    assert [len(r["cells"]) for r in partial] == [1, 2, 3, 4]
    assert [r["complete"] for r in partial] == [False, False, False, True]
    assert partial[-1]["cells"] == json.loads(json.dumps(res["cells"])) and res["complete"]
    return res


def test_the_unprotected_split_gives_the_device_f_theta_and_the_server_the_view(result: dict) -> None:
    cells = {(tuple(c["split"]), c["sigma"]): c for c in result["cells"]}
    assert len(cells) == 4
    const = result["reference"]["constant"]
    for kj in ((1, 2), (2, 2)):
        clean, noisy = cells[(kj, 0.0)], cells[(kj, 4.0)]
        # no noise: the device's rear with its own skips is F_Θ itself (an independent reference:
        # the unsplit public network's output on the same blocks)
        assert clean["legitimate"]["mae"] < 1e-5 and clean["legit_useful"]
        # the server's public rear without the device's skips still shows the room
        assert clean["attacks"]["server rear"]["corr"] > 0.5 and clean["attack_recovers_view"]
        # noise 4x the sent tensor's std costs the device its image
        assert noisy["legitimate"]["mae"] > clean["legitimate"]["mae"] + 0.01
        assert noisy["protection"] == "noise 4x" and noisy["sent_std"] == clean["sent_std"] > 0
        assert set(noisy["attacks"]) == {"server rear", "trained rear"}
        assert noisy["strongest"]["corr"] == max(a["corr"] for a in noisy["attacks"].values())
    # the device's share grows with its front
    assert 0 < cells[((1, 2), 0.0)]["device_share"] < cells[((2, 2), 0.0)]["device_share"] < 1
    assert const["mae"] > 0


def test_leakage_rows_read_both_audits_and_plan_prints_them(result: dict, scenes: dict[str, Path]) -> None:
    from typer.testing import CliRunner

    from toolkit.audit.frontier import leakage_rows, plot
    from toolkit.audit.network_config import attack_config
    from toolkit.audit.results import ImageScores, NetworkAuditResult, NetworkRow, References, StrongestAttack
    from toolkit.cli import app
    from toolkit.records import RecordError, to_json

    rows = leakage_rows(result)
    assert [r.split for r in rows] == [(1, 2), (1, 2), (2, 2), (2, 2)]
    assert [r.scores.corr for r in rows] == [c["strongest"]["corr"] for c in result["cells"]]
    const = ImageScores(**result["reference"]["constant"])
    good, bad = ImageScores(0.02, 0.9, 0.97), StrongestAttack(0.3, 0.1, 0.05, "swap@enc1.conv")
    network = NetworkAuditResult("room", "base", ["public"], [2, 2], 6, References(const),
                                 attack_config("tiny"), [NetworkRow("full", "run", good, swap=bad,
                                 reverse=StrongestAttack(0.02, 0.9, 0.97, "reverse#0"))]).to_json()
    (net_row,) = leakage_rows(network)
    assert net_row.attack == "reverse (reverse#0)" and net_row.scores.corr == 0.97
    assert net_row.constant == const and net_row.legitimate == good
    with pytest.raises(EvtoolError, match="not an audit JSON"):
        leakage_rows({"reference": {"constant": to_json(const)}})
    with pytest.raises(RecordError, match="rows"):  # a network audit's JSON that drifted
        leakage_rows({**network, "rows": [{**network["rows"][0], "legit": network["rows"][0]["legitimate"]}]})
    tmp = scenes["tmp"]
    (tmp / "frontier.json").write_text(json.dumps(result))
    (tmp / "network.json").write_text(json.dumps(network))
    pytest.importorskip("matplotlib")
    figure = plot(result, tmp / "fig" / "frontier.png", [dataclasses.replace(net_row, device_share=0.05)])
    import cv2

    img = cv2.imread(str(figure))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 300
    assert img.std() > 10  # drawn, not blank
    runner = CliRunner()
    out = runner.invoke(app, ["plan", "--audit", str(tmp / "frontier.json"),
                              "--audit", str(tmp / "network.json")], env={"COLUMNS": "240"})
    assert out.exit_code == 0, out.output
    assert "measured leakage" in out.output and "noise 4x" in out.output and "full" in out.output
    # the configuration table says what the audits measured at the private split (2,2)
    cells = [line for line in out.output.splitlines() if line.startswith("│")]  # table rows
    private = next(line for line in cells if "private split" in line)
    assert "the view (reverse (reverse#0), corr. 0.97)" in private, private
    public = next(line for line in cells if "sensor filter" in line)
    assert "public weights" in public
    (tmp / "bad.json").write_text("{}")
    out = runner.invoke(app, ["plan", "--audit", str(tmp / "bad.json")])
    assert isinstance(out.exception, EvtoolError) and "not an audit JSON" in str(out.exception)
    assert "splits at" not in out.output  # refused before the plan is printed


def test_the_frontier_refuses_what_it_cannot_measure(scenes: dict[str, Path]) -> None:
    from toolkit.audit.frontier import FrontierConfig, frontier
    from toolkit.models.checkpoint import load_checkpoint

    base = load_checkpoint(BASE)[0].eval()
    with pytest.raises(EvtoolError, match="scene not found"):
        frontier(scenes["tmp"] / "nope", [scenes["public"]], base)
    with pytest.raises(EvtoolError, match="public scene"):
        frontier(scenes["room"], [], base)
    with pytest.raises(EvtoolError, match=">= 0"):
        frontier(scenes["room"], [scenes["public"]], base, FrontierConfig(sigmas=(-1.0,)))
    with pytest.raises(EvtoolError, match="k = 0"):
        frontier(scenes["room"], [scenes["public"]], base, FrontierConfig(splits=((0, 2),)))
