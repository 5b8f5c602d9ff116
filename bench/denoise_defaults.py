"""Issue 46: the background-activity filter per preset, with the map's own spread in every cell.

    .venv/bin/python bench/denoise_defaults.py SCENE... [--denoise-ms 0,5,auto] [--map-draws 3]
                                               [--model CKPT] [--work DIR] [--json OUT]

The event row (``none``: the shipped base or ``--model``, the paper's protocol: 10-window query blocks) of
``evtool eval table`` on each scene, once per ``--denoise-ms`` setting (0: off, today's
default; ``auto``: decided per scene, its choice printed per scene), each (scene, setting)
mapped ``--map-draws`` times (seeded) and the draws pooled into
the cell and its 95% interval (scenes, then draws, then queries). Prints per condition and
setting: accuracy [interval] (queries, scenes), the draws' accuracies, and the change against
the filter off. Cached under ``--work`` like the table (a rerun adds only what is new). The
intensity camera is left out: it does not depend on the filter (``evtool eval table --tables b``
has it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", type=Path, nargs="+")
    ap.add_argument("--denoise-ms", default="0,5")
    ap.add_argument("--map-draws", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench-denoise-defaults"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--model", type=Path, default=None, help="a checkpoint (default: the shipped base)")
    args = ap.parse_args()
    import torch
    from _timing import cpu

    from runtime.server.mapping import colmap_logs
    from toolkit.eval import table as eval_table
    from toolkit.eval.table import Network, TableRunner, run_table, to_markdown
    from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint

    torch.set_num_threads(1)
    colmap_logs(args.work / "logs")
    model = args.model or SHIPPED_BASE
    net = load_checkpoint(model)[0].eval()
    eval_table.TABLES["events"] = (f"the event row ({model.name})", ("none",))
    print(f"CPU: {cpu()}; model {model}", flush=True)
    out: dict[str, object] = {"cpu": cpu(), "settings": {}}
    cells: dict[str, dict[str, dict[str, object]]] = {}
    for value in args.denoise_ms.split(","):
        t0 = time.perf_counter()
        # 0: off (a checkpoint's block settings unchanged: the cache keys of the filter off)
        setting = "auto" if value.strip() == "auto" else int(round(float(value) * 1000))
        label = "auto" if setting == "auto" else f"{float(value):g} ms"
        runner = TableRunner(args.work, Network(net), denoise=setting, map_draws=args.map_draws)
        report = run_table(args.scenes, runner, ["events"], progress_enabled=False)
        out["settings"][label] = report  # type: ignore[index]
        print(f"--- denoise {label} ({time.perf_counter() - t0:.0f} s)\n{to_markdown(report)}", flush=True)
        for c in report["cells"]:
            cells.setdefault(c["condition"], {})[label] = c
    print("| condition | setting | accuracy [95%] (queries, scenes) | draws | vs off |")
    print("| --- | --- | --- | --- | --- |")
    for cond, by in cells.items():
        base = by.get("0 ms", {}).get("accuracy")
        for setting, c in by.items():
            if not c.get("num_queries"):
                continue
            lo, hi = c["accuracy_95"]  # type: ignore[misc]
            draws = ", ".join(f"{a:.2f}" for a in c["draw_accuracy"])  # type: ignore[attr-defined]
            delta = "" if base is None or setting == "0 ms" else f"{c['accuracy'] - base:+.3f}"  # type: ignore[operator]
            print(f"| {cond} | {setting} | {c['accuracy']:.3f} [{lo:.2f}, {hi:.2f}] "
                  f"({c['num_queries']} q, {c['num_scenes']} s) | {draws} | {delta} |")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
