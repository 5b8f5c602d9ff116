"""Where the faces are, from a block's events: the sensor filter's learned mask.

Every mask the sensor filter could build from event density (the paper's ``E_s > μ + σ``, the
published median + MAD) selects background about as often as faces: on the simulator's
``people`` scenes the best of them covers 2–3× more of the faces than of the room, so blurring
the faces scrambles 40% of the room and localization fails. The same published filter applied
on the true face masks (dilated 7 px) blurs the faces as the paper reports and leaves
localization unchanged (docs/privacy.md). This module is that mask, learned: a small
convolutional network (``toolkit/train/face_mask.py`` trains and exports it; ``models/face-mask.onnx``
is the shipped one) maps four per-pixel summaries of the block volume to face logits; the mask
is the pixels above ``threshold``, dilated. It runs on the device with onnxruntime (no torch).

Inputs (:func:`mask_features`), from the block volume ``[unroll·B, H, W]`` of normalised voxels:
mean and standard deviation over the windows of the per-window activity ``Σ_b |E|``, and the
mean over the windows of ``|Σ_b E|`` and of ``Σ_b E`` (the net polarity): summaries that do not
depend on ``unroll``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from runtime.errors import EvtoolError

NUM_FEATURES = 4
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "face-mask.onnx"
FACE_MASK_FILE = "face_mask.onnx"  # its name in a device bundle


def model_path(mask_model: str | Path) -> Path:
    """The face mask model a filter setting names (``""``: the shipped one)."""
    return Path(mask_model) if str(mask_model) else DEFAULT_MODEL


def mask_features(volume: np.ndarray, num_bins: int) -> np.ndarray:
    """``[4, H, W]`` float32 summaries of a ``[unroll·num_bins, H, W]`` block volume."""
    t, h, w = volume.shape
    if num_bins < 1 or t % num_bins:
        raise EvtoolError(f"block volume of {t} bins is not a whole number of {num_bins}-bin windows")
    v = volume.reshape(t // num_bins, num_bins, h, w)
    act = np.abs(v).sum(1, dtype=np.float32)
    net = v.sum(1, dtype=np.float32)
    return np.stack([act.mean(0), act.std(0), np.abs(net).mean(0), net.mean(0)]).astype(np.float32)


class FaceMasker:
    """The learned face mask on onnxruntime: ``masker(volume, num_bins)`` -> ``[H, W]`` bool."""

    def __init__(self, path: str | Path, threshold: float = 0.5, dilate: int = 7,
                 threads: int = 1) -> None:
        from runtime.onnx_session import open_session

        path = Path(path)
        if not path.is_file():
            raise EvtoolError(f"face mask model {path} not found (models/face-mask.onnx is the "
                              "shipped one; `evtool face-mask train` makes another)")
        if not 0.0 < threshold < 1.0:
            raise EvtoolError(f"face mask threshold must be in (0, 1), got {threshold}")
        self.sess = open_session(path, threads, what="face mask model",
                                 fix="models/face-mask.onnx is the shipped one")
        inp = self.sess.get_inputs()[0]
        if len(inp.shape) != 4 or inp.shape[1] != NUM_FEATURES:
            raise EvtoolError(f"{path}: expected a face mask model with input [1, {NUM_FEATURES}, H, W], "
                              f"got {inp.shape}")
        self.input = inp.name
        self.logit = float(np.log(threshold / (1 - threshold)))
        self.kernel = np.ones((dilate, dilate), np.uint8) if dilate > 1 else None

    def logits(self, volume: np.ndarray, num_bins: int) -> np.ndarray:
        x = mask_features(volume, num_bins)[None]
        return self.sess.run(None, {self.input: x})[0][0, 0]

    def __call__(self, volume: np.ndarray, num_bins: int) -> np.ndarray:
        u = (self.logits(volume, num_bins) > self.logit).astype(np.uint8)
        if self.kernel is None:
            return u.astype(bool)
        return np.asarray(cv2.dilate(u, self.kernel, borderType=cv2.BORDER_CONSTANT,
                                     borderValue=0), bool)


@lru_cache(maxsize=4)
def face_masker(path: str, threshold: float, dilate: int) -> FaceMasker:
    """One session per (model, threshold, dilation) in a process."""
    return FaceMasker(model_path(path), threshold, dilate)
