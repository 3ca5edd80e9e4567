"""Terrain for a render: the surface sampled on a mesh lattice, the albedo cropped to a texture.

The world frame W (map CRS metres, z = elevation) and Blender's local frame convert in one place
(`LocalFrame`). Lattice spacings keep the surface's own samples as vertices (`mesh_spacing`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .blender import HeightField, Texture
from .errors import UserError
from .filters import fill_nearest
from .geotiff import Raster

MAX_UPSAMPLE = 4  # finest mesh: a quarter of the surface's posting


@dataclass(frozen=True)
class LocalFrame:
    """Blender's frame: world minus `origin` (the surface grid's centre and a round elevation)."""

    origin: np.ndarray

    def to_local(self, p_world) -> np.ndarray:
        return np.asarray(p_world, dtype=np.float64) - self.origin

    def heightfield(self, hf: HeightField) -> HeightField:
        return HeightField((hf.z - self.origin[2]).astype(np.float32), hf.x0 - self.origin[0],
                           hf.y0 - self.origin[1], hf.spacing)

    def texture(self, tex: Texture) -> Texture:
        return Texture(tex.data, tex.x0 - self.origin[0], tex.y0 - self.origin[1], tex.res)


def _intersect(a, b):
    return (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))


def mesh_spacing(surface_res: float, wanted: float) -> float:
    """Lattice spacing for a wanted ground resolution: an integer fraction (up to 1/4) or multiple of
    the surface's posting, so the surface's own samples stay vertices."""
    if wanted < surface_res:
        return surface_res / min(MAX_UPSAMPLE, math.ceil(surface_res / wanted - 1e-6))
    return surface_res * max(1, math.floor(wanted / surface_res + 1e-6))


def coarser_spacing(surface_res: float, spacing: float) -> float:
    """The next allowed lattice spacing above `spacing` (see `mesh_spacing`)."""
    if spacing < surface_res * (1 - 1e-9):
        return surface_res / (round(surface_res / spacing) - 1)
    return surface_res * (round(spacing / surface_res) + 1)


def sample_lattice(raster: Raster, bounds, spacing: float) -> HeightField:
    """Elevations on a lattice of `spacing` aligned with the raster's pixel centres, covering `bounds`
    within the raster (up to its outer pixel edges, edge values held). Upsampling is cubic, decimation
    is low-pass filtered; lattice points next to no-data are NaN."""
    g = raster.grid
    xc0, yc0 = (float(v) for v in g.pixel_to_world(0, 0))
    xmin, ymin, xmax, ymax = _intersect(bounds, g.bounds)
    # one node at or beyond each side, so the mesh covers the bounds' edges
    i0, i1 = math.floor((xmin - xc0) / spacing + 1e-9), math.ceil((xmax - xc0) / spacing - 1e-9)
    j0, j1 = math.floor((yc0 - ymax) / spacing + 1e-9), math.ceil((yc0 - ymin) / spacing - 1e-9)
    if i1 <= i0 or j1 <= j0:
        raise UserError("the requested region does not overlap the site")
    cols = np.arange(i0, i1 + 1) * (spacing / g.res)
    rows = np.arange(j0, j1 + 1) * (spacing / g.res)
    c_lo, c_hi = max(int(math.floor(cols[0])) - 4, 0), min(int(math.ceil(cols[-1])) + 5, g.width)
    r_lo, r_hi = max(int(math.floor(rows[0])) - 4, 0), min(int(math.ceil(rows[-1])) + 5, g.height)
    sub = raster.data[r_lo:r_hi, c_lo:c_hi].astype(np.float64)
    nan = ~np.isfinite(sub)
    z = np.full((len(rows), len(cols)), np.nan, np.float32)
    if not nan.all():
        sub = fill_nearest(sub)
        ratio = spacing / g.res
        if ratio > 1:
            sub = ndimage.gaussian_filter(sub, sigma=0.5 * ratio, mode="nearest")
        cc = np.clip(cols - c_lo, 0, sub.shape[1] - 1)
        rr = np.clip(rows - r_lo, 0, sub.shape[0] - 1)
        R, C = np.meshgrid(rr, cc, indexing="ij")
        z = ndimage.map_coordinates(sub, [R, C], order=3 if ratio < 1 else 1, mode="nearest").astype(np.float32)
        if nan.any():
            z[ndimage.map_coordinates(nan.astype(np.float32), [R, C], order=1, mode="nearest") > 0] = np.nan
    return HeightField(z, xc0 + i0 * spacing, yc0 - j0 * spacing, spacing)


def albedo_fraction(data: np.ndarray) -> np.ndarray:
    """Albedo raster -> reflectance 0..1 (integer images scaled by their type's maximum)."""
    if data.dtype.kind in "ui":
        return data.astype(np.float32) / np.float32(np.iinfo(data.dtype).max)
    return np.clip(data.astype(np.float32), 0.0, 1.0)


def texture_crop(raster: Raster, bounds, max_px: int = 4096) -> Texture:
    """The albedo covering `bounds` (one pixel of margin), block-averaged if over `max_px` a side."""
    g = raster.grid
    xmin, ymin, xmax, ymax = bounds
    c0 = max(int(math.floor((xmin - g.x0) / g.res)) - 1, 0)
    c1 = min(int(math.ceil((xmax - g.x0) / g.res)) + 1, g.width)
    r0 = max(int(math.floor((g.y0 - ymax) / g.res)) - 1, 0)
    r1 = min(int(math.ceil((g.y0 - ymin) / g.res)) + 1, g.height)
    data = albedo_fraction(raster.data[r0:r1, c0:c1])
    k = max(1, math.ceil(max(data.shape) / max_px))
    if k > 1:
        h, w = data.shape[0] // k * k, data.shape[1] // k * k
        data = data[:h, :w].reshape(h // k, k, w // k, k).mean(axis=(1, 3))
    return Texture(data, g.x0 + c0 * g.res, g.y0 - r0 * g.res, g.res * k)
