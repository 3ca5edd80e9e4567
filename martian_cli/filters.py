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


def fill_speckles(a: np.ndarray, max_cells: int) -> np.ndarray:
    """Holes (non-finite) of at most `max_cells` connected cells filled with the mean of their finite
    8-neighbours, repeated inwards; larger holes stay. A stereo DTM's speckle of one- or two-post holes
    would otherwise spread through a bilinear resampling onto every map pixel beside it."""
    bad = ~np.isfinite(a)
    if not bad.any() or max_cells < 1:
        return a
    labels, n = ndimage.label(bad, structure=np.ones((3, 3)))
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    todo = bad & (sizes[labels] <= max_cells)
    out = np.where(bad, 0.0, a).astype(np.float64)
    known = (~bad).astype(np.float64)
    kernel = np.ones((3, 3))
    while todo.any():
        s = ndimage.convolve(out * known, kernel, mode="constant")
        c = ndimage.convolve(known, kernel, mode="constant")
        ready = todo & (c > 0)
        if not ready.any():  # holes with no finite cell anywhere around them (an all-NaN raster): they stay
            break
        out[ready] = s[ready] / c[ready]
        known[ready] = 1.0
        todo &= ~ready
    out[bad & ~(known > 0)] = np.nan
    return out.astype(a.dtype, copy=False)
