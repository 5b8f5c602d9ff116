"""What the public base makes of real recordings: the gallery (``bench/gallery.py``,
docs/gallery.md) and the demo report's real-data section.

The recordings are other projects' test data in ``../shared/data/real/`` (its README names
them, their sources and licences); a user's fresh clone has none, so every caller treats their
absence as "nothing to show". They are short, so blocks hold fewer windows than the default 10
(E2VID's 0.35·W·H events per window; the Gen4.1 clip, 8.8 ms of driving, holds less than one
such window at 1280×720, so its windows are a quarter of it). Each image comes from the one
block step (:class:`runtime.device.blocks.BlockStep`), so it is what a device bundle exported
with these settings would reconstruct.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
REAL_DATA = REPO.parent / "shared" / "data" / "real"


@dataclass(frozen=True)
class RealSample:
    file: str
    what: str
    unroll: int = 2
    window_events: int | None = None  # None: E2VID's 0.35·W·H
    # (x0, y0, x1, y1) of the face in the sample's images, read off them by eye
    face_box: tuple[int, int, int, int] | None = None


SAMPLES = (
    RealSample("dvxplorer-sample.aedat4", "a real person before a plain wall (iniVation DVXplorer, "
               "320×240, 0.59 s; neuromorphs/tonic test data, GPL-3.0)", face_box=(150, 15, 250, 130)),
    RealSample("event-camera-py-sample.bag", "a ROS1 bag of EVT3 packets (640×480, 2.1 s; "
               "ros-event-camera/event_camera_py test data, Apache-2.0)"),
    RealSample("prophesee-gen41-sample.evt3.raw", "a street from a moving car (Prophesee Gen4.1, "
               "1280×720, 8.8 ms; open-neuromorphic/expelliarmus test data, GPL-2.0)",
               window_events=50_000),
)


def real_data_dir(folder: Path | None = None) -> Path | None:
    """``folder`` (or ``../shared/data/real``) when it holds at least one of the samples."""
    folder = REAL_DATA if folder is None else Path(folder)
    return folder if any((folder / s.file).is_file() for s in SAMPLES) else None


def reconstruct(path: Path, model: Any, sample: RealSample, sensor_filter: Any = None
                ) -> list[np.ndarray]:
    """Every block of a recording through the public network: [H, W] images in [0, 1]."""
    import torch

    from runtime.device.blocks import BlockSpec, BlockStep
    from runtime.device.windows import WindowSpec
    from runtime.io import open_events

    src = open_events(path)
    spec = BlockSpec(num_bins=model.cfg.num_bins, unroll=sample.unroll,
                     window=WindowSpec(num_events=sample.window_events), sensor_filter=sensor_filter)
    out = []
    with torch.no_grad():
        for blk in BlockStep(spec, src.width, src.height).blocks(src.chunks()):
            out.append(model.reconstruct_block(torch.from_numpy(blk.voxels)).numpy())
    return out


def save_pair(row: dict[str, Any], path: Path, max_width: int = 1280) -> Path:
    """One gallery row as a PNG: the image without | with the default sensor filter, scaled
    down to ``max_width`` pixels in all (the 1280x720 recording would be 2.6k wide)."""
    import cv2

    img, filt = row["image"], row["filtered"]
    pair = np.concatenate([img, np.ones((img.shape[0], 8), np.float32), filt], 1)
    if pair.shape[1] > max_width:
        scale = max_width / pair.shape[1]
        pair = cv2.resize(pair, (max_width, round(pair.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.clip(np.rint(pair * 255), 0, 255).astype(np.uint8)):
        raise OSError(f"could not write {path}")
    return path


def gallery(model: Any, folder: Path | None = None) -> list[dict[str, Any]]:
    """Per sample found: its description, the last block's image without and with the default
    sensor filter, and, where the face is known, the face-box sharpness ratio (filtered /
    unfiltered mean Sobel, over every block) and the wall's (the rest of the image)."""
    from runtime.device.filter import default_filter
    from toolkit import image_metrics as im
    from toolkit.audit.sensor import box_mask

    found = real_data_dir(folder)
    if found is None:
        return []
    rows = []
    for s in SAMPLES:
        path = found / s.file
        if not path.is_file():
            continue
        plain = reconstruct(path, model, s)
        if not plain:
            continue
        filtered = reconstruct(path, model, s, default_filter())
        row: dict[str, Any] = {"file": s.file, "what": s.what, "blocks": len(plain), "unroll": s.unroll,
                               "window_events": s.window_events, "image": plain[-1],
                               "filtered": filtered[-1]}
        if s.face_box is not None:
            face = box_mask([s.face_box], plain[0].shape)
            pairs = list(zip(plain, filtered, strict=True))
            ratio = [im.sharpness(f, face) / im.sharpness(p, face) for p, f in pairs]
            rest = [im.sharpness(f, ~face) / im.sharpness(p, ~face) for p, f in pairs]
            row |= {"face_box": list(s.face_box), "face_sharpness_ratio": float(np.mean(ratio)),
                    "rest_sharpness_ratio": float(np.mean(rest))}
        rows.append(row)
    return rows
