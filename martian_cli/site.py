"""Opening sites (a folder, or the built-in default site made and cached on first use), and sampling
and resampling their rasters. The folder layout and the `Site` handle: `site_folder`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import UserError
from .frames import Grid
from .geotiff import Raster
from .layout import SITE_JSON
from .map_sun import SITE_METADATA, read_metadata
from .site_folder import Site
from .synth import synth_site

DEFAULT_SITE_SEED = 0
DEFAULT_SITE_SIZE_M = 512.0


def load_site(folder: str | os.PathLike | None = None) -> Site:
    """Open a site folder; with None, the built-in default site (made and cached on first use)."""
    if folder is None:
        return default_site()
    folder = Path(folder)
    if not (folder / SITE_JSON).exists():
        raise UserError(f"{folder}: not a site folder (no {SITE_JSON}); make one with "
                        "`mars-mbl site synth --out DIR` or `mars-mbl site import`")
    meta = read_metadata(folder / SITE_JSON, SITE_METADATA)
    files = meta.get("files")
    for layer in ("dtm", "ortho"):
        if not isinstance(files, dict) or layer not in files:
            raise UserError(f"{folder}/{SITE_JSON} lists no {layer}; the site is incomplete, recreate it")
    return Site(folder, meta)


def cache_dir() -> Path:
    """User cache for mars-mbl (override with MARS_MBL_CACHE)."""
    env = os.environ.get("MARS_MBL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mars-mbl"


def default_site() -> Site:
    """The built-in default site: synthetic, seed 0, 512 m; generated once and cached."""
    folder = cache_dir() / f"default-site-seed{DEFAULT_SITE_SEED}-{int(DEFAULT_SITE_SIZE_M)}m"
    if not (folder / SITE_JSON).exists():
        synth_site(folder, seed=DEFAULT_SITE_SEED, size_m=DEFAULT_SITE_SIZE_M)
    return load_site(folder)


def sample_bilinear(raster: Raster, x, y) -> np.ndarray:
    """Bilinear sample of a raster at world x, y (NaN outside or where any neighbour is NaN)."""
    col, row = raster.grid.world_to_pixel(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    return sample_pixels(raster.data, col, row)


def sample_pixels(data: np.ndarray, col, row) -> np.ndarray:
    """Bilinear sample of an array at fractional pixel centres; NaN outside or next to NaN."""
    col = np.asarray(col, dtype=np.float64)
    row = np.asarray(row, dtype=np.float64)
    h, w = data.shape
    c0 = np.floor(col).astype(np.int64)
    r0 = np.floor(row).astype(np.int64)
    fc, fr = col - c0, row - r0
    inside = (c0 >= 0) & (r0 >= 0) & (c0 + 1 < w + (fc == 0)) & (r0 + 1 < h + (fr == 0))
    c0c, r0c = np.clip(c0, 0, w - 1), np.clip(r0, 0, h - 1)
    c1c, r1c = np.clip(c0 + 1, 0, w - 1), np.clip(r0 + 1, 0, h - 1)
    d = data.astype(np.float64, copy=False)
    v = (d[r0c, c0c] * (1 - fc) * (1 - fr) + d[r0c, c1c] * fc * (1 - fr)
         + d[r1c, c0c] * (1 - fc) * fr + d[r1c, c1c] * fc * fr)
    return np.where(inside, v, np.nan)


RESAMPLE_BLOCK_PIXELS = 1 << 22  # resample in row blocks of ~4 Mpx to bound memory


def resample_to(raster: Raster, grid: Grid, hold_edges: bool = False, label: str | None = None) -> np.ndarray:
    """`raster` on `grid` (float32), bilinear and NaN-aware, across Mars equirectangular CRSs.

    Where target pixel centres fall on source centres the pixels are copied (no NaN spreads from
    neighbours). hold_edges: the raster's outer half pixel (pixel-is-area) holds its edge values, NaN
    beyond; otherwise NaN outside the source centres. Row blocks bound memory; `label` shows a progress
    bar on large jobs.
    """
    src = raster.grid
    x, _ = grid.pixel_to_world(np.arange(grid.width), 0)
    _, y = grid.pixel_to_world(0, np.arange(grid.height))
    if not src.crs.same_as(grid.crs):
        _, lon = grid.crs.to_latlon(x, 0.0)
        lat, _ = grid.crs.to_latlon(0.0, y)
        x, _ = src.crs.from_latlon(0.0, lon)
        _, y = src.crs.from_latlon(lat, 0.0)
    cols, _ = src.world_to_pixel(x, 0.0)
    _, rows = src.world_to_pixel(0.0, y)
    if hold_edges:
        far = (np.abs(np.clip(cols, 0, src.width - 1) - cols) > 0.5)[None, :] | \
              (np.abs(np.clip(rows, 0, src.height - 1) - rows) > 0.5)[:, None]
        cols, rows = np.clip(cols, 0, src.width - 1), np.clip(rows, 0, src.height - 1)
    ci, ri = np.rint(cols), np.rint(rows)
    if np.allclose(cols, ci, rtol=0, atol=1e-6) and np.allclose(rows, ri, rtol=0, atol=1e-6):
        out = np.full(grid.shape, np.nan, dtype=np.float32)
        ok_c = (ci >= 0) & (ci < src.width)
        ok_r = (ri >= 0) & (ri < src.height)
        out[np.ix_(ok_r, ok_c)] = raster.data[np.ix_(ri[ok_r].astype(np.int64), ci[ok_c].astype(np.int64))]
    else:
        from rich.console import Console
        from rich.progress import track

        data = raster.data.astype(np.float64, copy=False)  # once, not per block
        out = np.empty(grid.shape, dtype=np.float32)
        block = max(1, RESAMPLE_BLOCK_PIXELS // grid.width)
        starts = range(0, grid.height, block)
        for r in track(starts, description=label or "resampling", disable=label is None or len(starts) < 8,
                       transient=True, console=Console(stderr=True)):
            C, R = np.meshgrid(cols, rows[r:r + block])
            out[r:r + block] = sample_pixels(data, C, R)
    if hold_edges:
        out[far] = np.nan
    return out
