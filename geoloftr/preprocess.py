"""What a matcher is fed, made one way for training (`make-triplets`) and for flight (`localize`).

A model is only as good as the agreement between what it trained on and what it is given: both sides
call these functions, and a test holds a stored triplet's (image1, depth1) against what `localize`
feeds the matcher for the same map window.

- Intensity: an integer image becomes 8-bit by a scale fixed for the whole image, from its declared bit
  depth (a map's sidecar, a camera's ADC) or else its dtype; never from a window's own content, so a dark
  window of a 16-bit map stays as dark as its neighbours. `image_bits` infers the depth of a whole query
  from its largest value (a 10-bit camera in a 16-bit PNG), once per image.
- Resizing: cv2's pixel-centre mapping (u' = (u + 0.5) s - 0.5), area-averaged when shrinking.
- Depth (Geo-LoFTR's I_C): orthographic depth below the map camera's top plane, sampled (not
  averaged: it is geometry) at the resized pixel centres, divided by the window's largest value, with
  invalid depth (DTM holes) as 0, the value no valid pixel takes (as the paper normalises each crop).
"""

from __future__ import annotations

import cv2
import numpy as np

from martian_cli.errors import UserError


def image_bits(image: np.ndarray) -> int:
    """The bit depth of a whole integer image: its dtype's, or fewer where its largest value says so
    (10- and 12-bit cameras often write 16-bit files). 8 for floats and empty images."""
    img = np.asarray(image)
    if img.dtype.kind not in "ui" or not img.size:
        return 8
    return min(8 * img.dtype.itemsize, max(8, int(np.ceil(np.log2(float(img.max()) + 1.0)))))


def float_white(data_max: float) -> float:
    """The value that is white in a float image whose largest value is `data_max`: 1.0 for a [0, 1]
    image, else 255.0. Decided once per image (a map: `geotiff.sample_max`), never per window, since a
    relit window of a [0, 1] map can pass 1."""
    return 1.0 if data_max <= 1.0 else 255.0


def to_uint8(image: np.ndarray, bits: int | None = None, white: float | None = None) -> np.ndarray:
    """Grayscale uint8. Integers are scaled from `bits` (default: their dtype's full range; uint16 by
    1/257); floats from `white` (`float_white` of the whole image; default: this array's own, [0, 1] when
    its max is <= 1, else [0, 255]); colour is averaged."""
    img = np.asarray(image)
    if img.ndim == 3:  # a channel axis: the mean of the colour channels (Mars images are near-grey)
        img = img[..., 0] if img.shape[2] == 1 else img[..., :3].mean(axis=2).astype(img.dtype)
    if img.dtype.kind in "ui":
        bits = bits or 8 * img.dtype.itemsize
        if img.dtype == np.uint8 and bits == 8:
            return img
        return np.clip(np.round(img.astype(np.float64) * (255.0 / (2**bits - 1))), 0, 255).astype(np.uint8)
    f = np.nan_to_num(img.astype(np.float32), nan=0.0)
    if white is None:
        white = float_white(float(f.max())) if f.size else 255.0
    f = f * np.float32(255.0 / white)
    return np.clip(np.round(f), 0, 255).astype(np.uint8)


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """An image resized to width x height (area-averaged when shrinking, bilinear when growing)."""
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if width < w else cv2.INTER_LINEAR)


def sample_depth(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear point samples of a depth (or elevation) raster at the pixel centres of a width x height
    resize of it; a neighbour without data makes the sample NaN (cv2's bilinear resize is exactly this)."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape == (height, width):
        return depth.copy()
    return cv2.resize(depth, (width, height), interpolation=cv2.INTER_LINEAR)


def normalize_depth(depth: np.ndarray) -> np.ndarray:
    """Depth divided by its largest finite value; NaN/inf -> 0 (float32)."""
    depth = np.asarray(depth, dtype=np.float32)
    finite = np.isfinite(depth)
    clean = np.where(finite, depth, 0.0).astype(np.float32)
    peak = float(np.abs(clean).max()) if clean.size else 0.0
    return clean / np.float32(peak) if peak > 0 else clean


def window_depth(elevation: np.ndarray, z_top: float, width: int, height: int) -> np.ndarray:
    """I_C of a map window: depth below `z_top` of its elevation, sampled at width x height, normalised."""
    return normalize_depth(sample_depth(np.float32(z_top) - np.asarray(elevation, np.float32), width, height))


def declared_bits(meta: dict | None, dtype, data_max=None) -> int:
    """The bit depth a map declares (its sidecar's exposure block, as the renderer writes it), else the
    one its values fill (`data_max`: a callable giving the map's largest value, asked only then; a 16-bit
    file often holds 8- or 12-bit data), else its dtype's: the one intensity scale for every window of
    that map. A declaration its values exceed is refused (a sidecar left from another file would
    saturate the whole map)."""
    bits = ((meta or {}).get("exposure") or {}).get("bits")
    full = 8 * np.dtype(dtype).itemsize if np.dtype(dtype).kind in "ui" else 8
    if isinstance(bits, int) and 1 <= bits <= full:
        peak = float(data_max()) if data_max is not None and bits < full else None
        if peak is not None and peak > 2**bits - 1:
            raise UserError(f"the map's sidecar declares {bits}-bit data (exposure.bits) but the map holds values "
                            f"up to {peak:g}; correct or remove exposure.bits")
        return int(bits)
    if data_max is not None and full > 8:
        peak = float(data_max())
        return min(full, max(8, int(np.ceil(np.log2(max(peak, 0.0) + 1.0)))))
    return full
