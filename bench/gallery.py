"""The shipped base on the real recordings of ``../shared/data/real/``: docs/gallery.md's images
and its face-box sharpness figure.

    .venv/bin/python bench/gallery.py [--model models/base-small.safetensors] [--out docs/gallery]

Writes ``OUT/<recording>.png`` (the last block without | with the default sensor filter) and
prints, per recording, the blocks, the time taken and, for the recording of a person, the face
box's sharpness ratio filtered / unfiltered (the paper's measure; ≤ 0.6 is issue 41's goal) next
to the rest of the image's. Does nothing without ``../shared`` (a user's fresh clone).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import torch

from toolkit.eval.real import gallery, real_data_dir, save_pair
from toolkit.models.checkpoint import load_checkpoint

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=REPO / "models" / "base-small.safetensors")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "gallery")
    ap.add_argument("--real", type=Path, default=None, help="folder of the recordings (../shared/data/real)")
    args = ap.parse_args()
    if real_data_dir(args.real) is None:
        print("no real recordings found (../shared/data/real): nothing to do")
        return
    torch.set_num_threads(2)
    model, _ = load_checkpoint(args.model)
    print(f"{platform.processor() or platform.machine()}, torch {torch.__version__}, model {args.model.name}")
    t0 = time.perf_counter()
    rows = gallery(model, args.real)
    for r in rows:
        name = save_pair(r, args.out / (r["file"].split(".")[0] + ".png"))
        face = (f"; face box {r['face_box']}: sharpness filtered/unfiltered {r['face_sharpness_ratio']:.2f}, "
                f"rest of the image {r['rest_sharpness_ratio']:.2f}" if "face_box" in r else "")
        print(f"{r['file']}: {r['blocks']} blocks of {r['unroll']} windows "
              f"({r['window_events'] or '0.35·W·H'} events each) -> {name.relative_to(REPO)}{face}")
    print(f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
