"""Photometric augmentation for training images, deterministic from a seed.

Geometry is never touched (the ground truth stays exact); only intensities change, so the matcher
learns to look past exposure, contrast and sensor noise differences between a flight image and the map.
Depth inputs are not augmented: they come from the DTM, not from a camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Photometric:
    """Ranges of the random changes; each draw is uniform within its range."""

    brightness: float = 0.1  # additive shift, +- this (image range 0..1)
    contrast: float = 0.25  # gain about the image mean, in [1 - c, 1 + c]
    gamma: float = 0.25  # exponent in [1 / (1 + g), 1 + g]
    noise: float = 0.02  # std of additive Gaussian noise, drawn in [0, this]


def seed_for(*keys: int) -> int:
    """A well-mixed 63-bit seed from integers (run seed, step, sample, image), stable across platforms."""
    return int(np.random.SeedSequence([int(k) & 0xFFFFFFFF for k in keys]).generate_state(1, np.uint64)[0]) >> 1


def augment(image: torch.Tensor, seed: int, params: Photometric = Photometric()) -> torch.Tensor:
    """Randomly change brightness, contrast, gamma and add noise to one image (values 0..1, any shape).

    The same seed gives the same result on any machine and in any worker process.
    """
    gen = torch.Generator().manual_seed(int(seed))

    def uniform(lo: float, hi: float) -> float:
        return lo + (hi - lo) * torch.rand((), generator=gen).item()

    x = image.detach().to(torch.float32).cpu()
    gain = uniform(1 - params.contrast, 1 + params.contrast)
    shift = uniform(-params.brightness, params.brightness)
    gamma = uniform(1 / (1 + params.gamma), 1 + params.gamma)
    sigma = uniform(0.0, params.noise)
    mean = x.mean()
    x = ((x - mean) * gain + mean + shift).clamp(0, 1) ** gamma
    x = x + sigma * torch.randn(x.shape, generator=gen)
    return x.clamp(0, 1).to(image.dtype).to(image.device)
