"""Issue 46: how much of each recording the background-activity filter removes, the quantity a
per-recording default (filter on where the sensor is noisy) would be chosen by.

    .venv/bin/python bench/denoise_share.py RECORDING... [--denoise-ms 5]

RECORDING: a simulated scene directory or any event file evtool reads (the real AEDAT4, EVT3 RAW
and ROS1 bag of ../shared/data/real). Per recording: its sensor, events per second, the share of
events the filter (runtime/device/denoise.py, dt = --denoise-ms) removes, and that removed rate
per pixel (Hz): for iid noise at r Hz/pixel a noise event passes with probability about
1 - exp(-8 r dt), so a noisy sensor shows a high share and a high rate. Prints the CPU.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml
from _timing import cpu

from runtime.device.denoise import measure_background
from runtime.io import open_events


def preset_of(path: Path) -> str:
    meta = path / "scene.yaml"
    if path.is_dir() and meta.is_file():
        return str(yaml.safe_load(meta.read_text()).get("config", {}).get("preset", "?"))
    return "real"


def removed_share(path: Path, dt_us: int) -> dict[str, float | int | str]:
    src = open_events(path)
    bg = measure_background(src.chunks(), src.width, src.height, dt_us, seconds=None)
    return {"recording": path.name, "preset": preset_of(path), "sensor": f"{src.width}x{src.height}",
            "events": bg.events, "seconds": round(bg.seconds, 2),
            "events_per_s": bg.events / bg.seconds, "removed_share": bg.share,
            "removed_hz_per_pixel": bg.hz_per_pixel}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recordings", nargs="+", type=Path)
    ap.add_argument("--denoise-ms", type=float, default=5.0)
    args = ap.parse_args()
    print(f"CPU: {cpu()}; dt = {args.denoise_ms} ms")
    print("| recording | preset | sensor | events/s | removed | removed Hz/pixel |")
    print("| --- | --- | --- | --- | --- | --- |")
    rows = [removed_share(p, int(round(args.denoise_ms * 1000))) for p in args.recordings]
    for r in rows:
        print(f"| {r['recording']} | {r['preset']} | {r['sensor']} | {r['events_per_s']:.3g} | "
              f"{r['removed_share']:.1%} | {r['removed_hz_per_pixel']:.2f} |")
    by: dict[str, list[float]] = {}
    for r in rows:
        by.setdefault(str(r["preset"]), []).append(float(r["removed_share"]))
    print("per preset (min-max removed): " + "; ".join(
        f"{k} {min(v):.1%}-{max(v):.1%}" for k, v in sorted(by.items())))


if __name__ == "__main__":
    main()
