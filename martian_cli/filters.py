"""Raster filters shared by the renderer, the site synthesis, relighting and shape from shading."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage


def gaussian_blur(a: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of a float raster (edges held), as float32; the raster itself at sigma <= 0."""
    if sigma_px <= 0:
        return a
    return cv2.GaussianBlur(a.astype(np.float32, copy=False), (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)


def normalized_blur(values: np.ndarray, weight: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Gaussian mean of `values` (normalised convolution) and the local weight density."""
    den = gaussian_blur(weight, sigma_px)
    return gaussian_blur(values * weight, sigma_px) / np.maximum(den, 1e-6), den


def fill_nearest(a: np.ndarray) -> np.ndarray:
    """Non-finite values replaced by the nearest finite one (so filters and splines stay finite)."""
    bad = ~np.isfinite(a)
    if not bad.any():
        return a
    idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
    return a[tuple(idx)]
