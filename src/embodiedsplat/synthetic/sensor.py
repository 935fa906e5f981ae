"""Structured-light RGB-D sensor model: axial noise, holes at edges / grazing angles / far range, dropouts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class SensorNoise:
    """Depth and colour corruption of the synthetic sensor (all zero = perfect sensor).

    Axial noise follows Nguyen et al. 2012 (Kinect): sigma(z) = a + b (z - 0.4)^2 metres.
    """

    axial_a: float = 0.0012
    axial_b: float = 0.0019
    min_range: float = 0.3
    max_range: float = 6.0
    grazing_cos: float = 0.15
    """Pixels whose surface makes |cos| < this with the ray are holes."""
    edge_jump: float = 0.06
    """Relative depth jump in a 3x3 window that marks a depth edge."""
    edge_drop: float = 0.6
    """Probability that a depth-edge pixel is a hole."""
    dropout: float = 0.02
    """Fraction of pixels lost in random blobs."""
    rgb_sigma: float = 3.0
    """Colour noise (0-255 units)."""


def corrupt_depth(depth: torch.Tensor, normal: torch.Tensor, ray_cos: torch.Tensor, noise: SensorNoise,
                  rng: np.random.Generator) -> np.ndarray:
    """[H, W] metres (0 = none) -> [H, W] uint16 millimetres with sensor noise and holes."""
    z = depth.numpy().astype(np.float64)
    H, W = z.shape
    valid = (z > noise.min_range) & (z < noise.max_range)
    valid &= ray_cos.numpy() >= noise.grazing_cos
    zt = torch.from_numpy(z)[None, None]
    hi = F.max_pool2d(zt, 3, 1, 1)[0, 0].numpy()
    lo = -F.max_pool2d(-zt, 3, 1, 1)[0, 0].numpy()
    edge = (hi - lo) > noise.edge_jump * np.maximum(z, 1e-3)
    valid &= ~(edge & (rng.random((H, W)) < noise.edge_drop))
    if noise.dropout > 0:  # blobs: threshold a blurred low-resolution random field
        coarse = torch.from_numpy(rng.random((1, 1, max(H // 16, 1), max(W // 16, 1))))
        field = F.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False)[0, 0].numpy()
        field += 0.15 * rng.random((H, W))
        valid &= field < np.quantile(field, 1 - noise.dropout)
    sigma = noise.axial_a + noise.axial_b * (z - 0.4) ** 2
    noisy = z + rng.normal(size=z.shape) * sigma
    mm = np.where(valid, np.round(noisy * 1000.0), 0).clip(0, 65534)
    return mm.astype(np.uint16)


def corrupt_rgb(rgb: torch.Tensor, noise: SensorNoise, rng: np.random.Generator) -> np.ndarray:
    """[H, W, 3] float [0, 1] -> [H, W, 3] uint8 with Gaussian noise."""
    img = rgb.numpy() * 255.0 + rng.normal(size=rgb.shape) * noise.rgb_sigma
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
