"""What the simulator's `people` scenes give the privacy filters to work with, measured on a
scene (docs/simulator.md, docs/privacy.md):

    .venv/bin/python bench/people_scene.py SCENE [--every 5]

- events per face pixel over events per room pixel (±20 ms around each frame, median over the
  frames with a face): an event-density mask can find faces only where this is well above 1;
- the face detector (dlib HOG, the audit's) on the scene's intensity frames: faces in the masks,
  detections, and detections on a face (whether the detector fires on these faces at all).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from toolkit.audit.sensor import detector_on_frames, face_detector, face_event_ratio


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene", type=Path)
    ap.add_argument("--every", type=int, default=5, help="detector on every N-th frame")
    args = ap.parse_args()
    ratio, frames = face_event_ratio(args.scene)
    print(f"{args.scene}: a face makes {ratio:.2f}x the room's events per pixel "
          f"(median over {frames} frames with a face)")
    det = face_detector()
    if det is None:
        print("face detector: pip install '.[audit]' (dlib)")
        return
    d = detector_on_frames(det, args.scene, args.every)
    print(f"face detector on every {args.every}th frame ({d['frames']} frames): {d['faces']} faces "
          f"in the masks, {d['detections']} detections, {d['detections_on_a_face']} on a face")


if __name__ == "__main__":
    main()
