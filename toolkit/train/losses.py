"""Image losses and measures used in training and evaluation (torch).

- ``ssim``: structural similarity with an 11-tap Gaussian window (sigma 1.5), images in [0, 1].
- ``l1_ssim``: the default distance d of DESIGN §3 / paper eq. (recon): ``L1 + (1 - SSIM)``;
  the paper uses LPIPS, whose backbone weights cannot be fetched here.
- ``sobel_sharpness``: s(.) of the paper's eq. (adv): mean Sobel gradient magnitude.
- ``correlation``: Pearson correlation of each image with its target, the audit's measure
  (``toolkit.image_metrics.correlation``) per sample and differentiable.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _gauss(size: int = 11, sigma: float = 1.5, device: torch.device | None = None) -> Tensor:
    x = torch.arange(size, dtype=torch.float32, device=device) - size // 2
    g = torch.exp(-(x ** 2) / (2 * sigma ** 2))
    return g / g.sum()


def ssim(a: Tensor, b: Tensor, c1: float = 0.01 ** 2, c2: float = 0.03 ** 2) -> Tensor:
    """Mean SSIM of [N, 1, H, W] images (reflect padding, so borders count)."""
    g = _gauss(device=a.device)
    kx = g.view(1, 1, 1, -1)
    ky = g.view(1, 1, -1, 1)

    def blur(x: Tensor) -> Tensor:
        x = F.pad(x, (5, 5, 5, 5), mode="reflect")
        return F.conv2d(F.conv2d(x, kx), ky)

    mu_a, mu_b = blur(a), blur(b)
    saa = blur(a * a) - mu_a ** 2
    sbb = blur(b * b) - mu_b ** 2
    sab = blur(a * b) - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * sab + c2)
    den = (mu_a ** 2 + mu_b ** 2 + c1) * (saa + sbb + c2)
    return (num / den).mean()


def l1_ssim(a: Tensor, b: Tensor) -> Tensor:
    return (a - b).abs().mean() + (1 - ssim(a, b))


_SOBEL = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])


def sobel_sharpness(img: Tensor) -> Tensor:
    """Mean Sobel gradient magnitude of [N, 1, H, W] images (paper's s)."""
    kx = _SOBEL.to(img).view(1, 1, 3, 3)
    ky = _SOBEL.t().to(img).view(1, 1, 3, 3)
    x = F.pad(img, (1, 1, 1, 1), mode="replicate")
    gx, gy = F.conv2d(x, kx), F.conv2d(x, ky)
    return torch.sqrt(gx ** 2 + gy ** 2 + 1e-12).mean()


def correlation(a: Tensor, b: Tensor, eps: float = 1e-6) -> Tensor:
    """Pearson correlation of [N, 1, H, W] images with their targets, one value per sample [N]
    (near 0 when either is flat: ``eps`` in the denominator)."""
    x = a.flatten(1) - a.flatten(1).mean(1, keepdim=True)
    y = b.flatten(1) - b.flatten(1).mean(1, keepdim=True)
    return (x * y).sum(1) / torch.sqrt((x * x).sum(1) * (y * y).sum(1) + eps)
