"""A light-level sweep: events against the intensity camera as the light falls, Table loc_eval
(b) at every level, one table and one plot.

    .venv/bin/python bench/low_light.py [--preset dark|hdr] [--levels 1 0.1 0.01]
        [--seeds 9201 9202] [--duration 12] [--log-eps EPS ...] [--work low-light]
        [--sensor FIELD=VALUE ...] [--model M] [--plot sweep.png] [--json sweep.json]

``dark``: the `dark` preset (the low-light DVS and the metering APS: docs/simulator.md) at
``--illumination`` = each level of full light (~300 lux, so a level is ``300 × level`` lux of
uniform light). ``hdr``: the `hdr` preset with its one lamp at ``800 lm × level`` (its indirect
light, ~6 lux at 800 lm over ~80% of the room, scales with the flux: ``Φ ρ / (A (1 − ρ))``,
docs/simulator.md). Every sensor setting is the preset's (datasheet-derived; nothing is tuned
here); ``--log-eps`` replaces the event sensor's log floor (``log(I + eps)``) to compare floors,
and ``--sensor`` sets other fields of the event sensor (``toolkit.simulator.esim.SensorModel``)
for an ablation, e.g. ``--sensor shot_noise_hz=0`` (no shot noise) or ``--sensor
bandwidth_hz=0`` (an ideal photoreceptor): what a physical effect costs, not a setting to use.

For each level and floor the held-out scenes (``--seeds``, ``--duration`` s) are simulated
into ``--work`` (once) and tabled by ``evtool eval table --tables b`` (cache ``WORK/cache``:
a rerun, or a run with another ``--model``, reuses the scenes, the images and the intensity
camera's cells). Prints a markdown table per floor: each level's lux, both sensors' accuracy
with its 95% interval (hierarchical bootstrap over scenes, 3 map draws, queries) and query
count, and the ratio events / intensity; the levels where the intensity camera is at or below
the paper's low-light figure (0.26) and where the events reach 1.5× it. ``--plot`` draws
accuracy against lux for both sensors (needs matplotlib, the ``report`` extra). About 8 min per
level and seed for 12 s scenes on 2 cores (simulation, reconstructions, COLMAP).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
BASE = REPO / "models" / "base-small.safetensors"
PAPER_INTENSITY = 0.26  # the paper's Table loc_eval, low lighting, intensity camera
PAPER_EVENTS = 0.68  # ... its events (reconstruction) in the same split
HDR_LAMP_LM = 800.0  # the hdr preset's lamp
HDR_INDIRECT_LUX = 6.0  # its indirect light at 800 lm (docs/simulator.md)


def scene_config(preset: str, level: float, seed: int, duration: float, log_eps: float | None,
                 sensor: dict[str, float] | None = None) -> Any:
    from toolkit.simulator import preset_config

    if preset == "dark":
        cfg = preset_config("dark", seed=seed, duration_s=duration, illumination=level)
    elif preset == "hdr":
        cfg = preset_config("hdr", seed=seed, duration_s=duration, lamp_flux_lm=HDR_LAMP_LM * level)
    else:
        raise SystemExit(f"--preset must be dark or hdr, got {preset!r}")
    if log_eps is not None:
        cfg = dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, log_eps=log_eps))
    if sensor:
        fields = {f.name for f in dataclasses.fields(cfg.sensor)}
        bad = sorted(set(sensor) - fields)
        if bad:
            raise SystemExit(f"unknown sensor field(s) {', '.join(bad)} (have {', '.join(sorted(fields))})")
        typed = {k: type(getattr(cfg.sensor, k))(v) for k, v in sensor.items()}  # int fields stay int
        cfg = dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, **typed))
    return cfg


def parse_sensor(items: list[str]) -> dict[str, float]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--sensor takes FIELD=VALUE, got {item!r}")
        out[key] = float(value)
    return out


def lux(preset: str, level: float) -> float:
    """The level's light in lux: uniform (dark) or the lamp's indirect light (hdr)."""
    from toolkit.simulator.simulate import SimConfig

    return level * (SimConfig.full_light_lux if preset == "dark" else HDR_INDIRECT_LUX)


def cell(report: dict[str, Any], method: str) -> dict[str, Any]:
    """The method's one cell; a sensor whose query part holds no whole block (too few events
    for one block of windows in low light) has no queries: it localizes nothing (0 of 0)."""
    cells = [c for c in report["cells"] if c["method"] == method]
    if len(cells) != 1:
        raise SystemExit(f"expected one {method} cell, got {len(cells)}")
    if not cells[0].get("num_queries"):
        return {**cells[0], "num_queries": 0, "accuracy": 0.0, "accuracy_95": [0.0, 0.0]}
    return cells[0]


def fmt(c: dict[str, Any]) -> str:
    if not c["num_queries"]:
        return "no query: too few events for one block"
    lo, hi = c["accuracy_95"]
    return f"{c['accuracy']:.2f} [{lo:.2f}, {hi:.2f}] ({c['num_queries']} q)"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="dark", choices=("dark", "hdr"))
    ap.add_argument("--levels", "--illumination", type=float, nargs="+", default=[0.01],
                    help="Light levels: of full light (dark) or of the lamp's 800 lm (hdr).")
    ap.add_argument("--log-eps", type=float, nargs="+", default=[None],
                    help="Event sensor log floors to compare (default: the preset's).")
    ap.add_argument("--seeds", type=int, nargs="+", default=[9201, 9202])
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--work", type=Path, default=Path("low-light"))
    ap.add_argument("--sensor", nargs="+", default=[], metavar="FIELD=VALUE",
                    help="Event sensor fields to change (an ablation).")
    ap.add_argument("--model", type=Path, default=BASE)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    from toolkit.simulator import simulate_scene

    sensor = parse_sensor(a.sensor)
    tag = "".join(f"-{k}{v:g}" for k, v in sorted(sensor.items()))
    rows: list[dict[str, Any]] = []
    for eps in a.log_eps:
        for level in sorted(a.levels, reverse=True):
            scenes = []
            floor = ("" if eps is None else f"-eps{eps:g}") + tag
            for seed in a.seeds:
                out = a.work / f"{a.preset}-{level:g}{floor}-{seed}"
                if not (out / "scene.yaml").is_file():
                    simulate_scene(out, scene_config(a.preset, level, seed, a.duration, eps, sensor),
                                   txt=False)
                scenes.append(out)
            js = a.work / f"table-{a.preset}-{level:g}{floor}-{a.model.stem}.json"
            subprocess.run([sys.executable, "-m", "toolkit.cli", "eval", "table", *map(str, scenes),
                            "--model", str(a.model), "--tables", "b", "--work", str(a.work / "cache"),
                            "--json", str(js)], check=True, stdout=subprocess.DEVNULL)
            rep = json.loads(js.read_text())
            ev, it = cell(rep, "none"), cell(rep, "intensity")
            rows.append({"preset": a.preset, "level": level, "lux": lux(a.preset, level),
                         "log_eps": eps, "events": ev, "intensity": it,
                         "ratio": ev["accuracy"] / it["accuracy"] if it["accuracy"] else None})
            print(f"  {a.preset} {level:g} ({rows[-1]['lux']:.3g} lux): events {fmt(ev)}, "
                  f"intensity {fmt(it)}", flush=True)
    print(f"\n## {a.preset}: events vs the intensity camera as the light falls; base {a.model.name}, "
          f"seeds {a.seeds}, {a.duration:g} s{', sensor ' + str(sensor) if sensor else ''}\n")
    for eps in a.log_eps:
        sub = [r for r in rows if r["log_eps"] == eps]
        print(f"event log floor: {'the preset' + chr(39) + 's' if eps is None else eps}\n")
        print("| level | lux | events (reconstruction) | intensity camera | events / intensity |")
        print("| --- | --- | --- | --- | --- |")
        for r in sub:
            ratio = "—" if r["ratio"] is None else f"{r['ratio']:.2f}×"
            print(f"| {r['level']:g} | {r['lux']:.3g} | {fmt(r['events'])} | "
                  f"{fmt(r['intensity'])} | {ratio} |")
        fails = [r["lux"] for r in sub if r["intensity"]["accuracy"] <= PAPER_INTENSITY]
        wins = [r["lux"] for r in sub if r["events"]["accuracy"] >= 1.5 * r["intensity"]["accuracy"]
                and r["events"]["accuracy"] > 0]
        print(f"\nintensity camera at or below the paper's {PAPER_INTENSITY}: "
              f"{', '.join(f'{x:.3g} lux' for x in fails) or 'at no level'}; events >= 1.5x the "
              f"camera: {', '.join(f'{x:.3g} lux' for x in wins) or 'at no level'}\n")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    if a.plot:
        plot(rows, a.plot, a.preset)


def plot(rows: list[dict[str, Any]], out: Path, preset: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for eps in dict.fromkeys(r["log_eps"] for r in rows):
        sub = sorted((r for r in rows if r["log_eps"] == eps), key=lambda r: r["lux"])
        x = [r["lux"] for r in sub]
        tag = "" if eps is None else f" (log floor {eps:g})"
        for key, label, style in (("events", "events (reconstruction)", "o-"),
                                  ("intensity", "intensity camera", "s--")):
            y = [r[key]["accuracy"] for r in sub]
            err = [[v - r[key]["accuracy_95"][0] for v, r in zip(y, sub, strict=True)],
                   [r[key]["accuracy_95"][1] - v for v, r in zip(y, sub, strict=True)]]
            ax.errorbar(x, y, yerr=err, fmt=style, capsize=3, label=label + tag)
    ax.axhline(PAPER_INTENSITY, color="grey", lw=0.8, ls=":", label="paper, low light: intensity")
    ax.axhline(PAPER_EVENTS, color="grey", lw=0.8, ls="-.", label="paper, low light: events")
    ax.set_xscale("log")
    ax.set_xlabel("uniform light, lux" if preset == "dark" else "the lamp's indirect light, lux")
    ax.set_ylabel("accuracy (0.1 m, 5°)")
    ax.set_ylim(-0.03, 1.03)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"plot: {out}")


if __name__ == "__main__":
    main()
