"""Which filtered faces a recogniser still knows, and why: per face box, how much of it the
sensor filter's mask covered, whether it touches the image border, and the recogniser's
distance between the filtered and the unfiltered face.

    .venv/bin/python bench/face_misses.py SCENE... [--old-default] [--max-blocks 16] [--all]
    .venv/bin/python bench/face_misses.py SCENE... --detector

``--detector`` (no recogniser, no network; every block of each scene): how many of the faces
(connected parts of the face mask at a block's end, >= 100 px) the detector's boxes cover by at
least half, split into faces touching the left or right border and the others, for the boxes
of the block alone, with the sure boxes (>= 0.6) of the block before, and each with the border
mirror; the share of the pixels away from the faces (15 px) the boxes touch; the median
probability of the boxes on a face and of those elsewhere.

Every ``SCENE`` is simulated with face masks (``evtool simulate --preset people-real``, e.g.
with held-out face photographs ``--face-set``); blocks of 10 windows in stream order, the base
network (torch), the default filter (``--old-default``: without the detector's border mirror
and memory, the default before them). The face
boxes are the audit's (:func:`toolkit.audit.identity.face_boxes` of the mask at the block's end).
Prints, per scene, the faces still "the same person" (distance < 0.6) with their cover and
place, and a summary: of the recognisable faces, how many the mask missed entirely and how many
of those enter or leave at the border. Needs the ``audit`` extra (dlib's recogniser).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _timing import cpu  # noqa: E402

from runtime.device.blocks import BlockSpec, BlockStep  # noqa: E402
from runtime.device.filter import default_filter  # noqa: E402
from runtime.io import open_events  # noqa: E402
from runtime.io.scene import load_scene  # noqa: E402
from toolkit.audit.identity import SAME_PERSON, Recogniser, describe_faces, face_boxes  # noqa: E402
from toolkit.audit.sensor import MIN_FACE_PIXELS  # noqa: E402
from toolkit.models.checkpoint import SHIPPED_BASE, load_checkpoint  # noqa: E402

UNROLL = 10


def faces_of(scene: Path, model, rec: Recogniser, old: bool, max_blocks: int) -> list[dict]:  # noqa: ANN001
    import torch

    sc = load_scene(scene)
    src = open_events(scene)
    ev = src.read().events
    plain = BlockStep(BlockSpec(unroll=UNROLL), src.width, src.height)
    cfg = (dataclasses.replace(default_filter(), detect_mirror=0, detect_memory=0, detect_track=0)
           if old else default_filter())
    filt = BlockStep(BlockSpec(unroll=UNROLL, sensor_filter=cfg), src.width, src.height)
    wins = list(plain.windows([ev]))
    out = []
    for s in list(range(0, len(wins) - UNROLL + 1, UNROLL))[:max_blocks]:
        vol = plain.volume(wins[s:s + UNROLL])
        span = (int(wins[s]["t"][0]), int(wins[s + UNROLL - 1]["t"][-1]))
        vox, mask = filt.from_volume_and_mask(vol, span)  # every block, in order: the memory
        boxes = face_boxes(sc.mask_at(span[1]), MIN_FACE_PIXELS)
        if not boxes:
            continue
        with torch.no_grad():
            a = model.reconstruct_block(torch.from_numpy(plain.from_volume(vol))).numpy()
            b = model.reconstruct_block(torch.from_numpy(vox)).numpy()
        du, df = describe_faces(rec, [a, b], [boxes, boxes])
        for box, x, y in zip(boxes, du, df, strict=True):
            x0, y0, x1, y1 = box
            out.append({"block": s // UNROLL, "box": box, "cover": float(mask[y0:y1, x0:x1].mean()),
                        "border": x0 == 0 or y0 == 0 or x1 >= src.width or y1 >= src.height,
                        "d": None if x is None or y is None else float(np.linalg.norm(x - y))})
    return out


def detector_recall(scene: Path) -> None:
    import cv2

    from runtime.device.face_detect import boxes_mask, detector_boxes
    from runtime.device.filter import DEFAULT_MIN_FACE, DEFAULT_MIRROR, SURE

    cfg = default_filter()
    sc = load_scene(scene)
    src = open_events(scene)
    plain = BlockStep(BlockSpec(unroll=UNROLL), src.width, src.height)
    wins = list(plain.windows([src.read().events]))
    blocks = []  # (faces [(pixels, touches the border)], away-from-faces pixels, boxes per mirror)
    for s in range(0, len(wins) - UNROLL + 1, UNROLL):
        vol = plain.volume(wins[s:s + UNROLL])
        truth = sc.mask_at(int(wins[s + UNROLL - 1]["t"][-1])) if sc.has_masks else \
            np.zeros((src.height, src.width), bool)
        n, lab, st, _ = cv2.connectedComponentsWithStats(truth.astype(np.uint8))
        faces = [(lab == c, st[c][0] == 0 or st[c][0] + st[c][2] >= src.width)
                 for c in range(1, n) if st[c][4] >= 100]
        away = ~cv2.dilate(truth.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
        boxes = {m: detector_boxes(vol, DEFAULT_MIN_FACE, cfg.detect_threshold, "", m, SURE)
                 for m in (0, DEFAULT_MIRROR)}
        blocks.append((faces, away, boxes))
    print(f"\n## {scene.name}: {len(blocks)} blocks, detector recall (faces covered >= half)")
    print("| boxes | faces at the border | faces inside | pixels away from faces touched |")
    print("| --- | --- | --- | --- |")
    for mirror in (0, DEFAULT_MIRROR):
        for memory in (0, 1):
            hit = {True: [0, 0], False: [0, 0]}
            touched = []
            for i, (faces, away, boxes) in enumerate(blocks):
                b = boxes[mirror]
                if memory and i:
                    before = blocks[i - 1][2][mirror]
                    b = np.concatenate([b, before[before[:, 4] >= SURE]])
                m = boxes_mask(b, away.shape, cfg.detect_grow)
                touched.append(m[away].mean())
                for face, border in faces:
                    hit[border][1] += 1
                    hit[border][0] += m[face].mean() >= 0.5
            label = (f"{'mirrored ' + str(mirror) + ' px' if mirror else 'plain'}"
                     f"{', + the sure boxes of the block before' if memory else ''}")
            print(f"| {label} | {hit[True][0]}/{hit[True][1]} | {hit[False][0]}/{hit[False][1]} | "
                  f"{np.mean(touched):.3f} |")
    on, off = [], []
    for faces, away, boxes in blocks:
        every = np.zeros(away.shape, bool)
        for face, _ in faces:
            every |= face
        for x1, y1, x2, y2, p in boxes[0]:
            box = every[max(0, int(y1)):int(y2) + 1, max(0, int(x1)):int(x2) + 1]
            (on if box.size and box.mean() > 0.3 else off).append(p)
    med = {k: float(np.median(v)) if v else float("nan") for k, v in (("on", on), ("off", off))}
    print(f"box probability, median: on a face {med['on']:.2f} ({len(on)} boxes), "
          f"elsewhere {med['off']:.2f} ({len(off)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--old-default", action="store_true",
                    help="the default filter without the border mirror and the memory")
    ap.add_argument("--max-blocks", type=int, default=16)
    ap.add_argument("--all", action="store_true", help="print every face box, not only the recognisable")
    ap.add_argument("--detector", action="store_true",
                    help="the detector's recall and false alarms over every block (no recogniser)")
    a = ap.parse_args()
    print(cpu())
    if a.detector:
        for scene in a.scenes:
            detector_recall(scene)
        return
    model = load_checkpoint(SHIPPED_BASE)[0].eval()
    rec = Recogniser.load()
    total = {"faces": 0, "same": 0, "missed": 0, "border": 0, "covered_same": 0}
    for scene in a.scenes:
        rows = faces_of(scene, model, rec, a.old_default, a.max_blocks)
        print(f"\n## {scene.name}: {len(rows)} face boxes, "
              f"{'the old default (no mirror or memory)' if a.old_default else 'the default filter'}")
        for r in rows:
            same = r["d"] is not None and r["d"] < SAME_PERSON
            if same or a.all:
                d = "-" if r["d"] is None else f"{r['d']:.2f}"
                print(f"block {r['block']:3d} box {r['box']} cover {r['cover']:.2f} "
                      f"{'border' if r['border'] else 'inside'} d {d}{'  SAME PERSON' if same else ''}")
            total["faces"] += 1
            total["same"] += same
            total["missed"] += same and r["cover"] < 0.5
            total["border"] += same and r["cover"] < 0.5 and r["border"]
            total["covered_same"] += same and r["cover"] >= 0.5
        covered = [r["d"] for r in rows if r["cover"] >= 0.5 and r["d"] is not None]
        if covered:
            print(f"faces the mask covers (>= half): {len(covered)}, distance min {min(covered):.2f}, "
                  f"median {np.median(covered):.2f}")
    t = total
    print(f"\nall scenes: {t['same']} of {t['faces']} faces still the same person; {t['missed']} of them "
          f"the mask missed (< half covered), {t['border']} of those at the image border; "
          f"{t['covered_same']} covered and still the same person")


if __name__ == "__main__":
    main()
