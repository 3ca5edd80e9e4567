"""Cut a site from real products: a DTM (HiRISE .IMG or GeoTIFF) and an orthoimage (HiRISE .JP2 + .LBL
or GeoTIFF), resampled onto one consistent grid pair.

The site lives in the ortho's CRS and on the ortho's own pixel lattice, so the ortho is copied pixel for
pixel wherever the CRSs agree (no interpolation blur in the image the matchers see). The DTM grid covers
the same bounds with posts of k ortho pixels (k = the rounded resolution ratio, 4 for HiRISE 1 m / 0.25 m),
so every DTM post is exactly k x k ortho pixels; the smooth DTM takes the bilinear resampling.
The site's ortho is 8-bit like a synthetic site's, with DN 0 as no-data (HiRISE's CORE_NULL), tagged so
(GDAL_NODATA) for every reader.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import UserError
from .frames import Grid, MarsCRS
from .geotiff import Raster, read_geotiff, read_grid
from .hirise import label_grid, product_label, read_hirise_dtm, read_hirise_ortho
from .site import resample_to
from .site_folder import Site, check_out_folder, write_site


@dataclass
class Product:
    """One input product: where it is, its grid, and how to read a pixel window of it."""

    path: Path
    role: str  # "dtm" or "ortho"
    format: str  # "hirise-dtm", "hirise-ortho" or "geotiff"
    grid: Grid
    product_id: str | None = None

    def read(self, window: tuple[int, int, int, int]) -> Raster:
        if self.format == "hirise-dtm":
            return read_hirise_dtm(self.path, window)
        if self.format == "hirise-ortho":
            return read_hirise_ortho(self.path, window=window)
        raster = read_geotiff(self.path, window, elevation=self.role == "dtm")
        data = raster.data.astype(np.float32, copy=False)
        if self.role == "ortho" and raster.data.dtype.kind == "u":
            data[raster.data == 0] = np.nan  # DN 0 is no-data in integer orthos (HiRISE's CORE_NULL)
        return Raster(data, raster.grid)


def open_product(path: str | os.PathLike, role: str) -> Product:
    """Identify a DTM or ortho product by its suffix and read its georeferencing (no pixels)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.exists():
        raise UserError(f"{path}: no such file")
    if suffix in (".tif", ".tiff"):
        return Product(path, role, "geotiff", read_grid(path))
    wanted = {"dtm": ((".img", ".lbl"), "hirise-dtm", "a HiRISE DTM .IMG or a GeoTIFF"),
              "ortho": ((".jp2",), "hirise-ortho", "a HiRISE ortho .JP2 (with its .LBL) or a GeoTIFF")}
    suffixes, fmt, what = wanted[role]
    if suffix not in suffixes:
        raise UserError(f"{path}: the {role} must be {what}")
    label_path, label = product_label(path)
    pid = label.get("PRODUCT_ID")
    return Product(path, role, fmt, label_grid(label, label_path), None if pid is None else str(pid))


def grid_window(grid: Grid, bounds, pad: int = 0) -> tuple[int, int, int, int] | None:
    """Pixel window (col0, row0, width, height) of `grid` covering `bounds` (xmin, ymin, xmax, ymax) in
    metres plus `pad` pixels, clipped to the grid; None when they do not intersect."""
    xmin, ymin, xmax, ymax = bounds
    eps = 1e-6  # bounds on pixel edges must not gain a pixel from rounding noise

    def lo(v):
        return math.floor(v / grid.res + eps) - pad

    def hi(v):
        return math.ceil(v / grid.res - eps) + pad

    c0, c1 = max(0, lo(xmin - grid.x0)), min(grid.width, hi(xmax - grid.x0))
    r0, r1 = max(0, lo(grid.y0 - ymax)), min(grid.height, hi(grid.y0 - ymin))
    if c1 <= c0 or r1 <= r0:
        return None
    return c0, r0, c1 - c0, r1 - r0


def bounds_in(bounds, src: MarsCRS, dst: MarsCRS) -> tuple[float, float, float, float]:
    """Bounds from one Mars equirectangular CRS to another (x depends on lon only, y on lat only)."""
    if src.same_as(dst):
        return tuple(float(v) for v in bounds)
    xmin, ymin, xmax, ymax = bounds
    lat, lon = src.to_latlon([xmin, xmax], [ymin, ymax])
    x, y = dst.from_latlon(lat, lon)
    return float(x[0]), float(y[0]), float(x[1]), float(y[1])


def _latlon_text(bounds, crs: MarsCRS) -> str:
    lat, lon = crs.to_latlon([bounds[0], bounds[2]], [bounds[1], bounds[3]])
    return f"lat {lat[0]:.4f}..{lat[1]:.4f} N, lon {lon[0]:.4f}..{lon[1]:.4f} E"


def site_grids(dtm_grid: Grid, ortho_grid: Grid, center_latlon=None, size_m: float | None = None) -> tuple[Grid, Grid]:
    """The site's DTM grid and ortho grid: same bounds and CRS (the ortho's), the ortho on its own lattice,
    each DTM post exactly k x k ortho pixels. Centre (planetocentric lat, east lon) and size (metres,
    square) choose the crop; without them, the overlap of both products."""
    crs, res = ortho_grid.crs, ortho_grid.res
    dtm_b = bounds_in(dtm_grid.bounds, dtm_grid.crs, crs)
    ort_b = ortho_grid.bounds
    overlap = (max(dtm_b[0], ort_b[0]), max(dtm_b[1], ort_b[1]), min(dtm_b[2], ort_b[2]), min(dtm_b[3], ort_b[3]))
    if overlap[2] <= overlap[0] or overlap[3] <= overlap[1]:
        raise UserError(f"the DTM ({_latlon_text(dtm_b, crs)}) and the ortho ({_latlon_text(ort_b, crs)}) "
                        "do not overlap; pass products of the same place")
    k = max(1, round(dtm_grid.res / res))
    post = k * res

    def snap(v, rounding, origin):  # onto the ortho's pixel edges
        return origin + rounding((v - origin) / res) * res

    if center_latlon is None and size_m is None:
        x0 = snap(overlap[0] - 1e-6 * res, math.ceil, ortho_grid.x0)
        y0 = snap(overlap[3] + 1e-6 * res, math.floor, ortho_grid.y0)
        nx = math.floor((overlap[2] - x0) / post + 1e-6)
        ny = math.floor((y0 - overlap[1]) / post + 1e-6)
        if nx < 1 or ny < 1:
            raise UserError(f"the DTM and the ortho overlap by less than one DTM post ({post:.3f} m)")
    else:
        if size_m is None:
            raise UserError("--center needs --size (the side of the square crop, metres)")
        if not size_m > 0:
            raise UserError(f"--size {size_m}: must be a positive number of metres")
        if center_latlon is None:
            xc, yc = 0.5 * (overlap[0] + overlap[2]), 0.5 * (overlap[1] + overlap[3])
        else:
            lat, lon = (float(v) for v in center_latlon)
            if not -90.0 <= lat <= 90.0:
                raise UserError(f"--center latitude {lat}: must be within -90..90 degrees")
            lon = crs.lon0_deg + (lon - crs.lon0_deg + 180.0) % 360.0 - 180.0  # the product's 360 range
            xc, yc = (float(v) for v in crs.from_latlon(lat, lon))
        nx = ny = max(1, round(size_m / post))
        x0 = snap(xc - 0.5 * nx * post, round, ortho_grid.x0)
        y0 = snap(yc + 0.5 * ny * post, round, ortho_grid.y0)
        crop = (x0, y0 - ny * post, x0 + nx * post, y0)
        tol = 0.5 * res
        width, height = overlap[2] - overlap[0], overlap[3] - overlap[1]
        if nx * post > min(width, height) + tol:  # no centre would fit it
            fits = math.floor(min(width, height) / post + 1e-6) * post
            raise UserError(f"the {size_m:g} m crop is larger than the products: the DTM and ortho both cover only "
                            f"{width:.1f} x {height:.1f} m ({_latlon_text(overlap, crs)}); choose a --size of at "
                            f"most {fits:g} m")
        if (crop[0] < overlap[0] - tol or crop[1] < overlap[1] - tol
                or crop[2] > overlap[2] + tol or crop[3] > overlap[3] + tol):
            raise UserError(f"the {size_m:g} m crop ({_latlon_text(crop, crs)}) lies outside the products; "
                            f"the DTM and ortho both cover {_latlon_text(overlap, crs)}")
    return Grid(x0, y0, post, nx, ny, crs), Grid(x0, y0, res, nx * k, ny * k, crs)


def _read_covering(product: Product, grid: Grid) -> Raster:
    """The product's pixels under `grid`, plus one pixel of margin for bilinear neighbours."""
    window = grid_window(product.grid, bounds_in(grid.bounds, grid.crs, product.grid.crs), pad=1)
    if window is None:
        raise UserError(f"{product.path}: the crop lies outside the product; choose a crop inside it")
    return product.read(window)


def import_site(dtm_path: str | os.PathLike, ortho_path: str | os.PathLike, out_dir: str | os.PathLike,
                center_latlon: tuple[float, float] | None = None, size_m: float | None = None,
                name: str | None = None) -> Site:
    """Cut a site from a DTM and an orthoimage and write it to `out_dir` (products only, no truth).

    `center_latlon`: (planetocentric lat, east lon) degrees; `size_m`: side of the square crop, metres.
    Without both, the site is the overlap of the two products (which, for whole HiRISE products, is
    GBs: crop instead).
    """
    out_dir = Path(out_dir)
    dtm = open_product(dtm_path, "dtm")
    ortho = open_product(ortho_path, "ortho")
    recipe = {  # what makes the site: rerunning the same import may rewrite it, another may not
        "source": "import",
        "products": [{"role": p.role, "path": str(p.path.resolve()), "format": p.format,
                      "product_id": p.product_id, "res_m": p.grid.res} for p in (dtm, ortho)],
        "crop": ("overlap of both products" if center_latlon is None and size_m is None else
                 {"center_latlon": list(center_latlon) if center_latlon else None, "size_m": size_m}),
    }
    check_out_folder(out_dir, recipe)
    dtm_grid, ortho_grid = site_grids(dtm.grid, ortho.grid, center_latlon, size_m)

    dtm_data = resample_to(_read_covering(dtm, dtm_grid), dtm_grid, label="resampling DTM")
    if not np.isfinite(dtm_data).any():
        raise UserError(f"{dtm.path}: the DTM has no valid elevation in the crop (all no-data); choose a "
                        "crop inside its valid area")
    ortho_data = resample_to(_read_covering(ortho, ortho_grid), ortho_grid, label="resampling ortho")
    if not np.isfinite(ortho_data).any():
        raise UserError(f"{ortho.path}: the ortho has no valid pixels in the crop (all no-data); choose a "
                        "crop inside its valid area")
    ortho_dn, stretch = _to_dn(ortho_data)

    lat, lon = dtm_grid.crs.to_latlon(*dtm_grid.center)
    provenance = {
        **recipe,
        "resampling": f"ortho on its own lattice; DTM posts of {round(dtm_grid.res / ortho_grid.res)} ortho "
                      "pixels, bilinear; DTM NaN = no-data",
        "ortho_stretch": stretch,
    }
    return write_site(out_dir, name or out_dir.resolve().name, float(lat), float(lon),
                      {"dtm": Raster(dtm_data, dtm_grid), "ortho": Raster(ortho_dn, ortho_grid)}, provenance,
                      extra={"ortho_nodata": 0}, nodata={"ortho": 0})


def _to_dn(ortho: np.ndarray) -> tuple[np.ndarray, list[float] | None]:
    """Float ortho (NaN no-data) -> uint8 with 0 = no-data; 8-bit products keep their DNs, wider ones
    are stretched linearly from their valid range onto 1..255 (the stretch is returned for provenance)."""
    valid = np.isfinite(ortho)
    lo, hi = float(ortho[valid].min()), float(ortho[valid].max())
    stretch = None
    v = ortho
    if lo < 0.0 or hi > 255.0:
        stretch = [lo, hi]
        v = 1.0 + (ortho - lo) * (254.0 / max(hi - lo, 1e-12))
    return np.where(valid, np.clip(np.rint(v), 1, 255), 0).astype(np.uint8), stretch
