"""Events against the intensity camera as the light falls, with the event sensor's log floor
as a parameter: Table loc_eval (b) for `dark` scenes at a light level and a floor.

    .venv/bin/python bench/low_light.py [--illumination 0.01] [--log-eps 0.01 0.0003]
        [--seeds 9201 9202] [--duration 12] [--work low-light] [--model M]

For each floor, the held-out `dark` scenes (the preset's low-light DVS: docs/simulator.md "The
event camera's own low-light physics") are simulated at ``--illumination`` of full light
(the APS meters it as a camera does: ``aps_model: photon``, docs/simulator.md) with the event
sensor's log response ``log(I + eps)`` floored at ``--log-eps`` (the simulator's 0.01 of full
light's white is 40 dB below it; a DVS's published 120 dB range puts the floor near 3e-4 of a
300 lux room's white: docs/simulator.md "The event camera in low light"), then tabled by
``evtool eval table --tables b``, one column per floor (the scenes' condition names the floor
where it is not the preset's: ``dark@0.01+log_eps=0.0003``). Prints the table's markdown.
About 5 min per floor for two 12 s scenes on 2 cores (COLMAP and the reconstructions).
``--model`` picks the base that reconstructs the events (default the shipped
`models/base-small.safetensors`); a second run with another base reuses the scenes and the
intensity camera's cells from ``--work``.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

from toolkit.simulator import preset_config, simulate_scene

BASE = Path(__file__).resolve().parents[1] / "models" / "base-small.safetensors"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--illumination", type=float, default=0.01)
    ap.add_argument("--log-eps", type=float, nargs="+", default=[0.01, 3e-4])
    ap.add_argument("--seeds", type=int, nargs="+", default=[9201, 9202])
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--work", type=Path, default=Path("low-light"))
    ap.add_argument("--model", type=Path, default=BASE)
    a = ap.parse_args()
    scenes = []
    for eps in a.log_eps:
        for seed in a.seeds:
            base = preset_config("dark", seed=seed, duration_s=a.duration,
                                 illumination=a.illumination)
            cfg = dataclasses.replace(base, sensor=dataclasses.replace(base.sensor, log_eps=eps))
            out = a.work / f"dark-{a.illumination:g}-eps{eps:g}-{seed}"
            if not (out / "scene.yaml").is_file():
                simulate_scene(out, cfg, txt=False)
            scenes.append(out)
    md = a.work / f"table-{a.illumination:g}-{a.model.stem}.md"
    subprocess.run([sys.executable, "-m", "toolkit.cli", "eval", "table", *map(str, scenes),
                    "--model", str(a.model), "--tables", "b", "--work", str(a.work / "cache"),
                    "--markdown", str(md), "--json", str(md.with_suffix(".json"))],
                   check=True, stdout=subprocess.DEVNULL)
    print(f"## illumination {a.illumination:g}, event log floors {a.log_eps}, "
          f"base {a.model.name}\n")
    print(md.read_text())


if __name__ == "__main__":
    main()
