"""The secret noise watermark (paper §Network-Level, eqs. recon_noise / adv_noise; DESIGN §3).

``E_noise ~ N(0, 1)`` of shape ``[B, H, W]``, drawn once per room, added to every normalised
window voxel before the front: ``Ẽ = E + E_noise``. It is the device's secret: it lives in the
retrain run and the device bundle only, in files written 0600, and never reaches the server.

This module is its one home: :func:`make_watermark` (from ``os.urandom``; a fixed seed only for
tests, :func:`make_test_watermark`), :func:`save_watermark` (0600 from the first byte),
:func:`load_watermark` (shape, dtype and finiteness checks) and :func:`apply_watermark`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from runtime.errors import EvtoolError
from runtime.outputs import write_private

_DOMAIN = 0x5EC7E7  # separates the watermark's stream from any other use of a seed


def _draw(shape: tuple[int, int, int], seed: int, std: float) -> np.ndarray:
    if not (np.isfinite(std) and std > 0):
        raise EvtoolError(f"the watermark's standard deviation must be > 0, got {std}")
    rng = np.random.default_rng([seed, _DOMAIN])
    return (rng.standard_normal(shape) * std).astype(np.float32)


def make_watermark(num_bins: int, height: int, width: int, std: float = 1.0) -> np.ndarray:
    """A fresh secret watermark ``[B, H, W]`` float32, N(0, std²), from 128 bits of
    ``os.urandom``."""
    return _draw((num_bins, height, width), int.from_bytes(os.urandom(16), "little"), std)


def make_test_watermark(num_bins: int, height: int, width: int, seed: int,
                        std: float = 1.0) -> np.ndarray:
    """A reproducible watermark for tests and benchmarks. Not secret: never ship one."""
    return _draw((num_bins, height, width), seed, std)


def save_watermark(path: str | Path, watermark: np.ndarray) -> Path:
    """Save as ``.npy``, file mode 0600."""
    import io

    check_watermark(watermark)
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(watermark, dtype=np.float32), allow_pickle=False)
    return write_private(path, buf.getvalue())


def check_watermark(watermark: np.ndarray, shape: tuple[int, int, int] | None = None,
                    where: str = "watermark") -> np.ndarray:
    """Refuse anything but a finite ``[B, H, W]`` float32 array (of ``shape`` when given)."""
    if not isinstance(watermark, np.ndarray) or watermark.ndim != 3 or watermark.dtype != np.float32:
        got = (f"{watermark.shape} {watermark.dtype}" if isinstance(watermark, np.ndarray)
               else type(watermark).__name__)
        raise EvtoolError(f"{where}: a watermark is a [B, H, W] float32 array, got {got}")
    if shape is not None and watermark.shape != tuple(shape):
        raise EvtoolError(f"{where}: watermark shape {watermark.shape} does not match "
                          f"{tuple(shape)} (bins, height, width)")
    if not np.isfinite(watermark).all():
        raise EvtoolError(f"{where}: watermark holds NaN or infinite values")
    return watermark


def load_watermark(path: str | Path, shape: tuple[int, int, int] | None = None) -> np.ndarray:
    """Load and check a saved watermark (no pickles)."""
    path = Path(path)
    try:
        wm = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise EvtoolError(f"{path}: not a readable watermark ({e})") from None
    return check_watermark(wm, shape, str(path))


def apply_watermark(voxels: np.ndarray, watermark: np.ndarray | None) -> np.ndarray:
    """``voxels + watermark`` as a new float32 array (``voxels`` ``[..., B, H, W]``; the input
    is not modified). ``None`` returns a float32 copy."""
    out = np.array(voxels, dtype=np.float32, copy=True)
    if watermark is not None:
        if out.shape[-3:] != watermark.shape:
            raise EvtoolError(f"voxel shape {out.shape[-3:]} does not match the watermark's "
                              f"{watermark.shape}")
        out += watermark
    return out
