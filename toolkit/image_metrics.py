"""Image measures of the privacy audits (numpy + OpenCV), on images in [0, 1].

- :func:`sharpness`: the paper's ``s``: mean Sobel gradient magnitude (3x3 Sobel, as
  :func:`toolkit.train.losses.sobel_sharpness`), optionally inside a region;
- :func:`ssim_map`: SSIM per pixel (Gaussian window 11, sigma 1.5, the usual constants), so
  that SSIM can be averaged over a region (paper Table sensor_eval (b): faces vs background);
- :func:`psnr`, :func:`mae`, :func:`correlation` (Pearson), each optionally inside a region;
- :func:`best_constant_image`: the per-pixel median of a set of images, the image an
  attacker who learned nothing would output (the reference every attack is read against).
"""

from __future__ import annotations

import cv2
import numpy as np

_C1, _C2 = 0.01 ** 2, 0.03 ** 2


def _region(img: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    return img.ravel() if mask is None else img[mask]


def gradient_magnitude(img: np.ndarray) -> np.ndarray:
    x = np.asarray(img, np.float32)
    gx = cv2.Sobel(x, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(x, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    return np.sqrt(gx * gx + gy * gy)


def sharpness(img: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean Sobel gradient magnitude (inside ``mask`` when given)."""
    g = _region(gradient_magnitude(img), mask)
    return float(g.mean()) if g.size else float("nan")


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SSIM at every pixel of two [H, W] images in [0, 1] (reflected borders)."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)

    def blur(z: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(z, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    return ((2 * mx * my + _C1) * (2 * sxy + _C2)) / ((mx * mx + my * my + _C1) * (sxx + syy + _C2))


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    m = _region(ssim_map(a, b), mask)
    return float(m.mean()) if m.size else float("nan")


def mae(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = _region(np.abs(np.asarray(a, np.float64) - b), mask)
    return float(d.mean()) if d.size else float("nan")


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = _region((np.asarray(a, np.float64) - b) ** 2, mask)
    if not d.size:
        return float("nan")
    mse = float(d.mean())
    return float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))


def correlation(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Pearson correlation of the pixel values (0 when either image is flat)."""
    x = _region(np.asarray(a, np.float64), mask)
    y = _region(np.asarray(b, np.float64), mask)
    if x.size < 2:
        return float("nan")
    x, y = x - x.mean(), y - y.mean()
    den = float(np.sqrt((x * x).sum() * (y * y).sum()))
    return float((x * y).sum() / den) if den > 1e-12 else 0.0


def best_constant_image(images: np.ndarray) -> np.ndarray:
    """The fixed image with the least mean absolute error to ``images`` [N, H, W]: their
    per-pixel median."""
    return np.median(np.asarray(images, np.float32), axis=0)
