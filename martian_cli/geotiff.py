"""GeoTIFF read/write with a Mars equirectangular CRS, via tifffile.

Written files carry ModelPixelScale, ModelTiepoint and a GeoKeyDirectory (projected, user-defined
equirectangular on a Mars sphere, PixelIsArea) that GDAL reads back exactly; float rasters declare NaN
as no-data (GDAL_NODATA). Reads accept ModelPixelScale+ModelTiepoint or ModelTransformation, and can
read a window of a large file without loading the whole of it.
"""

from __future__ import annotations

import math
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tifffile

from .errors import UserError
from .fileio import atomic_path, check_file
from .frames import MARS_RADIUS_M, Grid, MarsCRS
from .layout import sidecar_of

TAG_PIXEL_SCALE, TAG_TIEPOINT, TAG_TRANSFORM = 33550, 33922, 34264
TAG_GEOKEYS, TAG_GEODOUBLES, TAG_GEOASCII, TAG_GDAL_NODATA = 34735, 34736, 34737, 42113

# GeoKey ids (GeoTIFF 1.1 spec)
GT_MODEL_TYPE, GT_RASTER_TYPE, GT_CITATION = 1024, 1025, 1026
GEOG_TYPE, GEOG_CITATION, GEOG_DATUM, GEOG_PM = 2048, 2049, 2050, 2051
GEOG_ANGULAR_UNITS, GEOG_ELLIPSOID, GEOG_SEMI_MAJOR, GEOG_SEMI_MINOR = 2054, 2056, 2057, 2058
PROJ_CS_TYPE, PCS_CITATION, PROJECTION, PROJ_COORD_TRANS, PROJ_LINEAR_UNITS = 3072, 3073, 3074, 3075, 3076
PROJ_STD_PARALLEL1, PROJ_FALSE_EASTING, PROJ_FALSE_NORTHING = 3078, 3082, 3083
PROJ_CENTER_LONG, PROJ_CENTER_LAT = 3088, 3089
USER_DEFINED, CT_EQUIRECTANGULAR, LINEAR_METER, ANGULAR_DEGREE = 32767, 17, 9001, 9102

# Heights no Mars DTM holds: the Hellas floor is about -8.2 km and Olympus Mons about +21.9 km on the MOLA
# areoid. Values beyond are an untagged no-data value (-9999, -32768, -3.4e38) read as ground.
MARS_ELEVATION_RANGE_M = (-9000.0, 22000.0)


@dataclass
class Raster:
    """A 2-D array on a georeferenced grid."""

    data: np.ndarray
    grid: Grid


def _geokeys(crs: MarsCRS) -> tuple[list[int], list[float], str]:
    doubles: list[float] = []
    ascii_parts: list[str] = []

    def dbl(value: float) -> tuple[int, int, int]:
        doubles.append(float(value))
        return (TAG_GEODOUBLES, 1, len(doubles) - 1)

    def asc(text: str) -> tuple[int, int, int]:
        offset = sum(len(p) for p in ascii_parts)
        ascii_parts.append(text + "|")
        return (TAG_GEOASCII, len(text) + 1, offset)

    keys = {
        GT_MODEL_TYPE: (0, 1, 1),  # projected
        GT_RASTER_TYPE: (0, 1, 1),  # PixelIsArea
        GT_CITATION: asc("Mars equirectangular"),
        GEOG_TYPE: (0, 1, USER_DEFINED),
        GEOG_CITATION: asc("GCS_Mars_2000_Sphere"),
        GEOG_DATUM: (0, 1, USER_DEFINED),
        GEOG_PM: (0, 1, 8901),  # reference meridian at 0
        GEOG_ANGULAR_UNITS: (0, 1, ANGULAR_DEGREE),
        GEOG_ELLIPSOID: (0, 1, USER_DEFINED),
        GEOG_SEMI_MAJOR: dbl(crs.radius_m),
        GEOG_SEMI_MINOR: dbl(crs.radius_m),
        PROJ_CS_TYPE: (0, 1, USER_DEFINED),
        PCS_CITATION: asc("Mars_Equirectangular"),
        PROJECTION: (0, 1, USER_DEFINED),
        PROJ_COORD_TRANS: (0, 1, CT_EQUIRECTANGULAR),
        PROJ_LINEAR_UNITS: (0, 1, LINEAR_METER),
        PROJ_STD_PARALLEL1: dbl(crs.lat_ts_deg),
        PROJ_FALSE_EASTING: dbl(0.0),
        PROJ_FALSE_NORTHING: dbl(0.0),
        PROJ_CENTER_LONG: dbl(crs.lon0_deg),
        PROJ_CENTER_LAT: dbl(0.0),
    }
    directory = [1, 1, 0, len(keys)]
    for key in sorted(keys):
        loc, count, value = keys[key]
        directory += [key, loc, count, value]
    return directory, doubles, "".join(ascii_parts)


def write_geotiff(path: str | os.PathLike, data: np.ndarray, grid: Grid, nodata: float | None = None) -> Path:
    """Write a single-band raster atomically; tiled and deflate-compressed when large. Floats carry the
    no-data tag NaN; an integer raster carries `nodata` when given (GDAL's tag)."""
    data = np.asarray(data)
    if data.ndim != 2 or data.shape != grid.shape:
        raise ValueError(f"raster shape {data.shape} does not match grid {grid.shape}")
    directory, doubles, ascii_text = _geokeys(grid.crs)
    tags = [
        (TAG_PIXEL_SCALE, "d", 3, (grid.res, grid.res, 0.0), True),
        (TAG_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, grid.x0, grid.y0, 0.0), True),
        (TAG_GEOKEYS, "H", len(directory), directory, True),
        (TAG_GEODOUBLES, "d", len(doubles), doubles, True),
        (TAG_GEOASCII, "s", 0, ascii_text, True),
    ]
    if data.dtype.kind == "f":
        tags.append((TAG_GDAL_NODATA, "s", 0, "nan", True))
    elif nodata is not None:
        tags.append((TAG_GDAL_NODATA, "s", 0, f"{nodata:g}", True))
    large = data.size >= 1024 * 1024
    path = Path(path)
    with atomic_path(path) as tmp:
        tifffile.imwrite(tmp, data, photometric="minisblack", extratags=tags,
                         tile=(256, 256) if large else None,
                         compression="zlib" if large else None,
                         compressionargs={"level": 1} if large else None)
    return path


def read_grid(path: str | os.PathLike) -> Grid:
    """Georeferencing of a GeoTIFF without reading its pixels."""
    path = check_file(path, "a GeoTIFF file")
    try:
        with tifffile.TiffFile(path) as tif:
            return _grid_of(tif.pages[0], path)
    except tifffile.TiffFileError as exc:
        raise UserError(f"{path}: not a readable TIFF ({exc})") from None


def _nodata_of(tags) -> float | None:
    """The GDAL no-data value the tags declare (NaN for "nan"), or None (none, or not a number)."""
    text = str(tags[TAG_GDAL_NODATA].value).strip() if TAG_GDAL_NODATA in tags else ""
    try:
        return float(text) if text else None
    except ValueError:
        return None


def read_nodata(path: str | os.PathLike) -> float | None:
    """The GDAL no-data value a GeoTIFF declares (`_nodata_of`), without reading its pixels."""
    path = check_file(path, "a GeoTIFF file")
    try:
        with tifffile.TiffFile(path) as tif:
            return _nodata_of(tif.pages[0].tags)
    except tifffile.TiffFileError as exc:
        raise UserError(f"{path}: not a readable TIFF ({exc})") from None


def integer_valid(path: str | os.PathLike, data: np.ndarray) -> np.ndarray | None:
    """Where integer pixels read from `path` (the whole raster or a window) are not its declared no-data
    value; None when nothing is no-data that way (floats carry theirs as NaN)."""
    if np.asarray(data).dtype.kind not in "ui":
        return None
    nd = read_nodata(path)
    return None if nd is None or not math.isfinite(nd) else np.asarray(data) != nd


def read_dtype(path: str | os.PathLike) -> np.dtype:
    """The pixel type of a GeoTIFF without reading its pixels."""
    path = check_file(path, "a GeoTIFF file")
    try:
        with tifffile.TiffFile(path) as tif:
            return tif.pages[0].dtype
    except tifffile.TiffFileError as exc:
        raise UserError(f"{path}: not a readable TIFF ({exc})") from None


SAMPLE_MAX_PIXELS = 16 << 20  # rasters up to this many pixels are read whole by sample_max
SAMPLE_MAX_WINDOWS, SAMPLE_MAX_WINDOW_PX = 8, 512  # larger ones: a grid of this many windows a side


def sample_max(path: str | os.PathLike) -> float:
    """The largest finite value of a raster: of all of it when small, else of a grid of windows spread
    over it (a multi-GB mosaic is not read whole to learn its bit depth)."""
    g = read_grid(path)
    if g.width * g.height <= SAMPLE_MAX_PIXELS:
        windows = [None]
    else:
        n, size = SAMPLE_MAX_WINDOWS, SAMPLE_MAX_WINDOW_PX
        cols = np.linspace(0, max(g.width - size, 0), n).astype(int)
        rows = np.linspace(0, max(g.height - size, 0), n).astype(int)
        windows = [(int(c), int(r), min(size, g.width), min(size, g.height)) for r in rows for c in cols]
    peak = -np.inf
    for w in windows:
        data = np.asarray(read_geotiff(path, w).data, dtype=np.float64)
        finite = data[np.isfinite(data)]
        if finite.size:
            peak = max(peak, float(finite.max()))
    return peak if np.isfinite(peak) else 0.0


def _grid_of(page, path) -> Grid:
    tags = page.tags
    if page.samplesperpixel > 1 and int(page.planarconfig) == 2:  # GDAL's INTERLEAVE=BAND
        raise UserError(f"{path}: {page.samplesperpixel} bands stored band by band; give a single-band raster "
                        "(gdal_translate -b 1 IN.tif OUT.tif)")
    if TAG_TRANSFORM in tags:
        m = np.asarray(tags[TAG_TRANSFORM].value, dtype=np.float64).reshape(4, 4)
        # a rotation term of float noise (1e-9 of a pixel, left by a reprojection) is still north-up:
        # 1e-6 of a pixel moves the far corner of a 100 000 px map by a tenth of a pixel
        if abs(m[0, 1]) > 1e-6 * abs(m[0, 0]) or abs(m[1, 0]) > 1e-6 * abs(m[0, 0]):
            raise UserError(f"{path}: rotated ModelTransformation is not supported; warp it north-up first")
        sx, sy, x0, y0 = m[0, 0], -m[1, 1], m[0, 3], m[1, 3]
    elif TAG_PIXEL_SCALE in tags and TAG_TIEPOINT in tags:
        sx, sy = tags[TAG_PIXEL_SCALE].value[:2]
        i, j, _, x, y, _ = tags[TAG_TIEPOINT].value[:6]
        x0, y0 = x - i * sx, y + j * sy
    else:
        raise UserError(f"{path}: GeoTIFF has no georeferencing (ModelPixelScale+ModelTiepoint or "
                        "ModelTransformation); add it with gdal_translate -a_ullr/-a_srs")
    crs = _crs_of(tags, path)  # first: degrees are refused as such, not as pixels that are not square
    if sx <= 0 or sy <= 0 or abs(sx - sy) > 1e-6 * sx:
        raise UserError(f"{path}: pixels must be square and north-up (scale {sx} x {sy}); resample it first")
    if _raster_is_point(tags):
        x0, y0 = x0 - 0.5 * sx, y0 + 0.5 * sy
    return Grid(float(x0), float(y0), float(sx), int(page.imagewidth), int(page.imagelength), crs)


def _geokey_values(tags) -> dict[int, object]:
    if TAG_GEOKEYS not in tags:
        return {}
    d = list(tags[TAG_GEOKEYS].value)
    doubles = list(tags[TAG_GEODOUBLES].value) if TAG_GEODOUBLES in tags else []
    ascii_text = tags[TAG_GEOASCII].value if TAG_GEOASCII in tags else ""
    out: dict[int, object] = {}
    for k in range(d[3]):
        key, loc, count, value = d[4 + 4 * k: 8 + 4 * k]
        if loc == 0:
            out[key] = value
        elif loc == TAG_GEODOUBLES:
            out[key] = doubles[value] if count == 1 else doubles[value:value + count]
        elif loc == TAG_GEOASCII:
            out[key] = ascii_text[value:value + count - 1]
    return out


def _raster_is_point(tags) -> bool:
    return _geokey_values(tags).get(GT_RASTER_TYPE) == 2


# ProjCoordTransGeoKey values (GeoTIFF 1.1) a user is likely to bring, for the error that names them
COORD_TRANS_NAMES = {1: "transverse Mercator", 7: "Mercator", 8: "Lambert conformal conic",
                     10: "Lambert azimuthal equal-area", 11: "Albers equal-area", 14: "stereographic",
                     15: "polar stereographic", 16: "oblique stereographic", 19: "orthographic",
                     20: "Miller cylindrical", 21: "orthographic", 22: "polyconic", 24: "sinusoidal",
                     26: "transverse cylindrical equal-area"}
TO_EQUIRECTANGULAR = ("reproject it to Mars equirectangular metres first, e.g. gdalwarp -t_srs "
                      "'+proj=eqc +lat_ts=LAT +lon_0=LON +R=3396190 +units=m' IN.tif OUT.tif (LAT, LON: the site's)")


def _sidecar_crs(path) -> MarsCRS:
    """The CRS a GeoKey-less GeoTIFF's sidecar records (as a render's `grid.crs`), or a UserError."""
    import json

    try:
        crs = json.loads(sidecar_of(path).read_text())["grid"]["crs"]
        if crs.get("projection", "equirectangular") != "equirectangular":
            raise ValueError(crs.get("projection"))
        return MarsCRS(float(crs.get("radius_m", MARS_RADIUS_M)), float(crs["lat_ts_deg"]), float(crs["lon0_deg"]))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise UserError(f"{path}: has no CRS (no GeoKeys, and no sidecar .json recording one); assign the site's, e.g. "
                        "gdal_edit.py -a_srs '+proj=eqc +lat_ts=LAT +lon_0=LON +R=3396190 +units=m' FILE.tif") from None


def _crs_of(tags, path="") -> MarsCRS:
    """The Mars equirectangular CRS the GeoKeys describe; any other projection, geographic degrees, an
    Earth EPSG system, units other than metres or a shifted origin is refused (read as equirectangular,
    it would give every pose a wrong latitude and longitude). A file without GeoKeys takes the CRS its
    sidecar (`<name>.json`, `grid.crs`) records, or is refused: read as lat_ts 0, lon0 0 it would be too."""
    if TAG_GEOKEYS not in tags:
        return _sidecar_crs(path)
    keys = _geokey_values(tags)
    model = keys.get(GT_MODEL_TYPE)
    if model not in (None, 1):
        kind = {2: "geographic (latitude/longitude in degrees)", 3: "geocentric"}.get(model, f"model type {model}")
        raise UserError(f"{path}: {kind}, not projected metres; {TO_EQUIRECTANGULAR}")
    pcs = keys.get(PROJ_CS_TYPE)
    if pcs not in (None, USER_DEFINED):
        raise UserError(f"{path}: in the coded projection EPSG:{pcs} (an Earth system), not Mars "
                        f"equirectangular; {TO_EQUIRECTANGULAR}")
    trans = keys.get(PROJ_COORD_TRANS)
    if trans not in (None, CT_EQUIRECTANGULAR):
        name = COORD_TRANS_NAMES.get(trans, f"projection code {trans}")
        raise UserError(f"{path}: {name} projection; mars-mbl reads equirectangular only: {TO_EQUIRECTANGULAR}")
    if keys.get(PROJ_LINEAR_UNITS) not in (None, LINEAR_METER):
        raise UserError(f"{path}: projected units code {keys[PROJ_LINEAR_UNITS]}, not metres; {TO_EQUIRECTANGULAR}")
    shifted = {k: float(keys[k]) for k in (PROJ_FALSE_EASTING, PROJ_FALSE_NORTHING, PROJ_CENTER_LAT)
               if k in keys and not isinstance(keys[k], str) and float(keys[k]) != 0.0}
    if shifted:
        raise UserError(f"{path}: equirectangular with a false easting/northing or a latitude of origin "
                        f"(GeoKeys {sorted(shifted)}), which mars-mbl does not model; {TO_EQUIRECTANGULAR}")
    radius = float(keys.get(GEOG_SEMI_MAJOR, MARS_RADIUS_M))
    lat_ts = float(keys.get(PROJ_STD_PARALLEL1, 0.0))
    lon0 = float(keys.get(PROJ_CENTER_LONG, keys.get(3084, 0.0)))  # 3084: ProjFalseOriginLong
    return MarsCRS(radius, lat_ts, lon0)


def read_geotiff(path: str | os.PathLike, window: tuple[int, int, int, int] | None = None,
                 elevation: bool = False) -> Raster:
    """Read a GeoTIFF (first band) or a window (col0, row0, width, height) of it.

    Windows of tiled or striped files decode only the segments they touch, so multi-GB mosaics can be
    cropped on a laptop. Float rasters come back as float32 with no-data as NaN. `elevation`: the caller
    reads heights, so every raster (unsigned integers too) comes back as float32 with its GDAL no-data
    value as NaN; otherwise unsigned-integer images keep their type and values. Elevations no Mars
    DTM holds (`MARS_ELEVATION_RANGE_M`) are refused.
    """
    path = check_file(path, "a GeoTIFF file")
    try:
        tif = tifffile.TiffFile(path)
    except tifffile.TiffFileError as exc:
        raise UserError(f"{path}: not a readable TIFF ({exc})") from None
    with tif:
        page = tif.pages[0]
        grid = _grid_of(page, path)
        if window is None:
            window = (0, 0, grid.width, grid.height)
        c0, r0, w, h = (int(v) for v in window)
        if w <= 0 or h <= 0 or c0 < 0 or r0 < 0 or c0 + w > grid.width or r0 + h > grid.height:
            raise UserError(f"{path}: window {window} lies outside the {grid.width}x{grid.height} raster")
        try:
            data = _read_window(tif, page, c0, r0, w, h)
        except ImportError as exc:  # a compression no installed codec decodes: the file may well be fine
            raise UserError(f"{path}: its {page.compression.name} compression cannot be decoded here ({exc}); "
                            "gdal_translate -co COMPRESS=DEFLATE IN.tif OUT.tif rewrites it") from None
        except (zlib.error, ValueError, OSError, EOFError, RuntimeError, tifffile.TiffFileError) as exc:
            if "imagecodecs" in str(exc):  # tifffile's "requires the 'imagecodecs' package": a codec, not damage
                raise UserError(f"{path}: its {page.compression.name} compression cannot be decoded here; "
                                "gdal_translate -co COMPRESS=DEFLATE IN.tif OUT.tif rewrites it") from None
            # a truncated file (short read, mmap past the end) or a damaged compressed tile
            raise UserError(f"{path}: corrupt or truncated GeoTIFF ({type(exc).__name__}: {exc}); re-create or "
                            "re-download the file") from None
        nd = _nodata_of(page.tags)
    if data.ndim == 3:  # multi-sample: keep the first band
        data = data[..., 0]
    declared = nd is not None and math.isfinite(nd)
    if data.dtype.kind == "f" or elevation or (declared and data.dtype.kind != "u"):
        data = data.astype(np.float32)
        if declared:
            data[data == np.float32(nd)] = np.nan
    if elevation:
        _check_mars_elevations(path, data)
    return Raster(data, grid.window(c0, r0, w, h))


def _check_mars_elevations(path: Path, data: np.ndarray) -> None:
    """Refuse finite heights outside `MARS_ELEVATION_RANGE_M` (tagged no-data is NaN by now)."""
    finite = data[np.isfinite(data)]
    if not finite.size:
        return
    lo, hi = float(finite.min()), float(finite.max())
    if lo < MARS_ELEVATION_RANGE_M[0]:
        value, side = lo, "below"
    elif hi > MARS_ELEVATION_RANGE_M[1]:
        value, side = hi, "above"
    else:
        return
    text = f"{value:.10g}"
    raise UserError(f"{path}: holds {text} m, {side} any Mars elevation: a no-data value without its tag? tag it: "
                    f"gdal_edit.py -a_nodata {text} {path}")


def _map_depth_of(path: Path) -> tuple[str, Path] | None:
    """(which, map sidecar) when `path` is a rendered map's depth or truth depth: the map's sidecar
    (maps/<name>.json) names it so. Those hold metres below the map's z_top, not elevations."""
    import json

    for which, suffix in (("truth_depth", "_truth_depth"), ("depth", "_depth")):
        if path.stem.endswith(suffix):
            sidecar = path.with_name(path.stem[: -len(suffix)] + ".json")
            try:
                meta = json.loads(sidecar.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(meta, dict) and meta.get(which) == path.name:
                return which.replace("_", " "), sidecar
    return None


def check_elevation_raster(path: str | os.PathLike, option: str = "--dtm") -> None:
    """Refuse what is not an elevation model: an 8-bit integer raster (an image, a map), or a rendered map's
    depth (metres below its z_top: the relief upside down)."""
    depth = _map_depth_of(Path(path))
    if depth is not None:
        raise UserError(f"{option} {path}: is the {depth[0]} of the map {depth[1].with_suffix('.tif').name} (metres "
                        f"below its z_top, as {depth[1].name} says), not an elevation; give the site's DTM (dtm.tif)")
    dtype = read_dtype(path)
    if dtype.kind in "ui" and dtype.itemsize == 1:
        raise UserError(f"{option} {path}: an 8-bit raster is an image, not an elevation model; give a DTM in "
                        "metres (float32, or 16/32-bit integers)")


def read_dtm_grid(path: str | os.PathLike, map_grid: Grid, option: str = "--dtm") -> Grid:
    """The grid of an elevation raster that is to serve a map: refused when it is an 8-bit image or in
    another CRS than the map (reproject first: posts are looked up by map coordinates)."""
    check_elevation_raster(path, option)
    grid = read_grid(path)
    if not grid.crs.same_as(map_grid.crs):
        raise UserError(f"{option} {path}: the DTM is in another CRS ({grid.crs.to_dict()}) than the map "
                        f"({map_grid.crs.to_dict()}); reproject it onto the map's CRS first")
    return grid


def covering_window(grid: Grid, bounds) -> tuple[int, int, int, int] | None:
    """The pixel window (col0, row0, w, h) of a raster on `grid` whose centres cover `bounds` (xmin, ymin,
    xmax, ymax) for bilinear sampling, or None when the raster does not reach that far."""
    xmin, ymin, xmax, ymax = bounds
    c0, r0 = grid.world_to_pixel(xmin, ymax)
    c1, r1 = grid.world_to_pixel(xmax, ymin)
    tol = 0.5 + 1e-6  # a map edge half a DTM post outside the outer centres still samples (edge replication)
    if c0 < -tol or r0 < -tol or c1 > grid.width - 1 + tol or r1 > grid.height - 1 + tol:
        return None
    a, b = max(0, math.floor(c0) - 1), max(0, math.floor(r0) - 1)
    c, d = min(grid.width, math.ceil(c1) + 2), min(grid.height, math.ceil(r1) + 2)
    return a, b, c - a, d - b


def read_dtm_cover(path: str | os.PathLike, map_grid: Grid, option: str = "--dtm",
                   what: str = "the map") -> tuple[Grid, tuple[int, int, int, int]]:
    """`read_dtm_grid`, and the DTM window covering the whole map; a DTM short of the map is refused
    with both extents named."""
    grid = read_dtm_grid(path, map_grid, option)
    window = covering_window(grid, map_grid.bounds)
    if window is None:
        xmin, ymin, xmax, ymax = map_grid.bounds
        dx0, dy0, dx1, dy1 = grid.bounds
        raise UserError(f"{option} {path} (x {dx0:.1f}..{dx1:.1f}, y {dy0:.1f}..{dy1:.1f} m) does not cover {what} "
                        f"(x {xmin:.1f}..{xmax:.1f}, y {ymin:.1f}..{ymax:.1f} m); give a DTM of the whole map area")
    return grid, window


def _read_window(tif, page, c0, r0, w, h) -> np.ndarray:
    if c0 == 0 and r0 == 0 and w == page.imagewidth and h == page.imagelength:
        return page.asarray()
    if page.is_memmappable:
        full = page.asarray(out="memmap")
        return np.array(full[r0:r0 + h, c0:c0 + w])
    # decode only the segments (tiles or strips) that intersect the window
    fh = tif.filehandle
    out = None
    if page.is_tiled:
        th, tw = page.tilelength, page.tilewidth
        tiles_across = -(-page.imagewidth // tw)
        wanted = [(ti, tj) for ti in range(r0 // th, (r0 + h - 1) // th + 1)
                  for tj in range(c0 // tw, (c0 + w - 1) // tw + 1)]
        index = [ti * tiles_across + tj for ti, tj in wanted]
        seg_h, seg_w = th, tw
    else:
        rps = page.rowsperstrip
        index = list(range(r0 // rps, (r0 + h - 1) // rps + 1))
        wanted = [(i, 0) for i in index]
        seg_h, seg_w = rps, page.imagewidth
    for (ti, tj), k in zip(wanted, index, strict=True):
        fh.seek(page.dataoffsets[k])
        raw = fh.read(page.databytecounts[k])
        seg, _, _ = page.decode(raw, k, jpegtables=page.jpegtables)  # JPEG tiles share one table (GDAL)
        seg = seg.reshape(seg.shape[-3], seg.shape[-2], -1) if seg.ndim >= 3 else seg[..., None]
        if out is None:
            out = np.zeros((h, w, seg.shape[-1]), dtype=seg.dtype)
        y0, x0 = ti * seg_h, tj * seg_w
        ys, ye = max(r0, y0), min(r0 + h, y0 + seg.shape[0])
        xs, xe = max(c0, x0), min(c0 + w, x0 + seg.shape[1])
        out[ys - r0:ye - r0, xs - c0:xe - c0] = seg[ys - y0:ye - y0, xs - x0:xe - x0]
    return out[..., 0] if out.shape[-1] == 1 else out
