"""Relighting on files (`mars-mbl relight`): a map GeoTIFF relit with a DTM GeoTIFF (same CRS, covering
it) to a sun given or computed by Mars24, the map's sun given or read from its metadata, both results
written as GeoTIFFs."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from .errors import UserError
from .fileio import check_outputs, check_tif_path, check_writable
from .geotiff import integer_valid, read_dtm_cover, read_geotiff, read_grid, read_nodata, write_geotiff
from .map_sun import required_map_sun
from .relight import relight
from .relight_config import RelightConfig
from .site import resample_to
from .sun import check_sun, daytime_sun


def relight_map(map_path, window, dtm_on_window, res_m: float, map_sun, target_sun, config: RelightConfig):
    """`relight` of a map GeoTIFF's pixels (`window`: col0, row0, w, h; None: all of it) with the DTM on
    that window: (relit, confidence, valid). An integer map's declared no-data (a collar, a gap) enters
    no fit and comes back 0 with confidence 0; `valid` marks the rest (None: no such no-data). One reader
    for `relight`, `localize --relight` and `make-triplets --relight`, so they relight alike."""
    image = read_geotiff(map_path, window).data
    valid = integer_valid(map_path, image)
    relit, conf = relight(image, dtm_on_window, res_m, map_sun, target_sun, config, valid=valid)
    return relit, conf, valid


def relight_geotiff(map_path: str | os.PathLike, dtm_path: str | os.PathLike, out_path: str | os.PathLike,
                    map_sun=None, target_sun=None, utc: str | None = None, date: str | None = None,
                    lmst: str | None = None, lat: float | None = None, lon: float | None = None,
                    confidence_path: str | os.PathLike | None = None,
                    config: RelightConfig = RelightConfig()) -> dict:
    """Relight a map GeoTIFF with a DTM GeoTIFF (same CRS, covering it) and write both results.

    The map's sun is `map_sun` (EL, AZ) or read by `map_sun_from_metadata`; the target's is
    `target_sun`, or Mars24 at `utc` / `date` + `lmst` at `lat`, `lon` (default: the map's centre from
    its georeferencing). Writes the relit map (the map's dtype, grid and CRS) to `out_path` and the
    confidence (float32 0..1) to `confidence_path` (default `<out>_confidence.tif`); everything is
    checked before anything is written. Returns a summary (suns, paths, grid, seconds).
    """
    t0 = time.perf_counter()
    config.validate()
    map_path, dtm_path = Path(map_path), Path(dtm_path)
    out_path = check_tif_path(out_path, "--out", "the relit GeoTIFF")
    conf_path = (check_tif_path(confidence_path, "--confidence", "the confidence raster") if confidence_path
                 else out_path.with_name(out_path.stem + "_confidence.tif"))
    if conf_path.resolve() == out_path.resolve():
        raise UserError(f"the confidence raster would overwrite the relit map at {out_path}; give another path")
    check_outputs({"--out": out_path, "--confidence": conf_path}, [map_path, dtm_path])
    check_writable(out_path, "--out")
    check_writable(conf_path, "--confidence")
    grid = read_grid(map_path)
    _, window = read_dtm_cover(dtm_path, grid)

    map_sun = check_sun(required_map_sun(map_path) if map_sun is None else map_sun, "map sun")
    timed = utc is not None or date is not None or lmst is not None
    if target_sun is not None and timed:
        raise UserError("give the flight's sun either as --query-sun EL,AZ or as a time (--utc, or --date with "
                        "--lmst), not both")
    if not timed and (lat is not None or lon is not None):  # they place a time's sun; alone they do nothing
        raise UserError("--lat/--lon place the sun of --utc or --date with --lmst; with --query-sun they do nothing: "
                        "drop them")
    when = None
    if target_sun is None:
        if not timed:
            raise UserError("give the flight's sun as --query-sun EL,AZ, or as --utc, or as --date with --lmst")
        if lat is None or lon is None:
            lat, lon = (float(v) for v in grid.crs.to_latlon(*grid.center))
        sun = daytime_sun(lat, lon, utc=utc, date=date, lmst=lmst, where=f", {lat:.3f} N {lon:.3f} E")
        target_sun = sun.el_az
        when = {"utc": sun.when["utc"], "lmst": sun.when["lmst"], "lat_deg": lat, "lon_east_deg": lon}
    target_sun = check_sun(target_sun, "query sun")

    dtm = resample_to(read_geotiff(dtm_path, window, elevation=True), grid)
    relit, conf, valid = relight_map(map_path, None, dtm, grid.res, map_sun, target_sun, config)
    nodata = None if valid is None else read_nodata(map_path)
    if valid is not None:  # written back as it was, tagged
        top = np.iinfo(relit.dtype).max
        clash = valid & (relit == nodata)  # a relit pixel may not read as no-data
        relit[clash] = nodata + 1 if nodata < top else nodata - 1
        relit[~valid] = nodata
    write_geotiff(out_path, relit, grid, nodata=nodata)
    write_geotiff(conf_path, conf, grid)
    return {"map": str(map_path), "dtm": str(dtm_path), "out": str(out_path), "confidence": str(conf_path),
            "map_sun": list(map_sun), "target_sun": list(target_sun), "when": when,
            "size_px": [grid.width, grid.height], "res_m": grid.res,
            "confident_fraction": float((conf > 0.5).mean()), "seconds": time.perf_counter() - t0}
