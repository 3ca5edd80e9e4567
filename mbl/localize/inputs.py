"""Localization's inputs, all checked before any work so bad input fails fast with one line: the query
image and its camera, the map, the outputs, the prior, a --dtm against the map's own depth, and the suns
a relight needs."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from geoloftr.preprocess import image_bits, to_uint8
from martian_cli.errors import UserError
from martian_cli.fileio import check_outputs, check_writable, read_json, read_user_json
from martian_cli.frames import Grid, PinholeCamera, camera_from_dict, sun_angle_deg
from martian_cli.geotiff import read_grid
from martian_cli.layout import MapFiles, sidecar_of
from martian_cli.map_sun import required_map_sun
from martian_cli.relight_config import RelightConfig
from martian_cli.sun import check_sun, daytime_sun

from ..geometry import DepthElevation, Elevation, map_sidecar, sidecar_z_top
from ..search import PixelBox
from .config import LocalizeConfig


@dataclass
class Inputs:
    """A query image with its camera and the map it is localized on."""

    image: np.ndarray  # uint8
    camera: PinholeCamera
    query_path: Path | None  # None for an array
    map_path: Path
    grid: Grid  # the map's


def read_inputs(query, map_path: str | os.PathLike, camera, dtm, prior, yaw_prior_deg: float | None,
                out, viz, cfg: LocalizeConfig, tilt_prior_deg: tuple[float, float] | None = None) -> Inputs:
    """The query (path or array), its camera (see `load_camera`) and the map grid, checked against each
    other and against the outputs (`check_outputs_of`), the prior, the yaw prior and the tilt prior."""
    query_path = None if isinstance(query, np.ndarray) else Path(query)
    image = to_uint8(query, image_bits(query)) if query_path is None else read_query(query_path)
    cam = load_camera(camera, query_path)
    if image.shape != (cam.height, cam.width):
        raise UserError(f"the camera is {cam.width}x{cam.height} px but the query image is "
                        f"{image.shape[1]}x{image.shape[0]}; pass the camera of this image")
    if min(image.shape) < cfg.min_query_px:
        raise UserError(f"the query is {image.shape[1]}x{image.shape[0]} px; it needs at least "
                        f"{cfg.min_query_px} px on each side")
    if yaw_prior_deg is not None and not math.isfinite(yaw_prior_deg):
        raise UserError(f"--yaw-prior {yaw_prior_deg}: must be a finite heading in degrees (clockwise from north)")
    check_tilt_prior(tilt_prior_deg, cfg.tilt_prior_sigma_deg)
    map_path = Path(map_path)
    check_outputs_of(out, viz, query_path, map_path, dtm, camera)
    grid = read_grid(map_path)
    if prior is not None and len(prior) not in (2, 3):
        raise UserError(f"prior {prior}: expected X,Y or X,Y,Z in map-CRS metres")
    return Inputs(image, cam, query_path, map_path, grid)


def check_tilt_prior(tilt_prior_deg, sigma_deg: float) -> None:
    """A camera attitude (pitch, roll) from an IMU: finite, looking down, with a positive accuracy."""
    if tilt_prior_deg is None:
        return
    if len(tilt_prior_deg) != 2 or not all(math.isfinite(v) and abs(v) < 90 for v in tilt_prior_deg):
        raise UserError(f"--tilt-prior {','.join(f'{v:g}' for v in tilt_prior_deg)}: expected PITCH,ROLL in degrees, "
                        "each finite and within (-90, 90) (0,0 is a nadir camera)")
    if not (math.isfinite(sigma_deg) and sigma_deg > 0):
        raise UserError(f"tilt prior sigma {sigma_deg:g} deg: must be a positive number of degrees")


def read_query(path: str | os.PathLike) -> np.ndarray:
    """A grayscale query image as uint8 (8/16-bit PNG or TIFF, or JPEG; colour averaged)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give the query image file")
    if not path.is_file():
        raise UserError(f"{path}: no such query image")
    img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise UserError(f"{path}: not a readable image (PNG, TIFF or JPEG expected)")
    return to_uint8(img, image_bits(img))


def load_camera(camera, query_path: str | os.PathLike | None) -> PinholeCamera:
    """`camera` as a PinholeCamera, a dict, or a JSON path; None: QUERY.json beside the query image."""
    if isinstance(camera, PinholeCamera):
        return camera
    if isinstance(camera, dict):
        return camera_from_dict(camera, "camera")
    if camera is None:
        if query_path is None:
            raise UserError("no camera given: pass camera=PinholeCamera(...) or a camera JSON")
        camera = sidecar_of(query_path)
        if not camera.exists():
            raise UserError(f"no camera: pass --camera CAM.json (there is no {camera.name} beside the query)")
    d = read_user_json(camera, "camera JSON")
    if not isinstance(d, dict):
        raise UserError(f"{camera}: expected a JSON object with the camera intrinsics")
    return camera_from_dict(d, str(camera))


def check_outputs_of(out, viz, query_path, map_path: Path, dtm, camera) -> None:
    """--out and --viz must be writable and must not overwrite an input (or an input's sidecar)."""
    if out is not None:
        check_writable(out, "--out")
    if viz is not None:
        check_writable(viz, "--viz")
    cam_path = camera if isinstance(camera, (str, os.PathLike)) else None
    check_outputs({"--out": out, "--viz": viz},
                  [query_path, map_path, MapFiles(map_path).depth, dtm, cam_path])


# ------------------------------------------------------------------- a DTM against the map's depth

# Measured on 256 m synthetic sites rendered at 0.5 m (RMS of DTM - map elevation after their median
# offset, whole map): DTMs of the same site agree within 0.16-0.62 m on gentle relief (2 m RMS: the true
# surface, stereo-failure patches, the DTM smoothed by up to 12 m) and 1.35 m on a rough one (20 m RMS);
# other sites' disagree by 1.85-3.0 m on gentle relief and 20 m on the rough one. Both grow with the
# relief, so the bound does: the larger of a floor and a share of the map's relief, about twice the worst
# same-site case and half the closest other site on either relief.
DTM_DISAGREE_FLOOR_M = 1.0
DTM_DISAGREE_RELIEF_FRACTION = 0.5  # of the map's own relief, RMS about its median
DTM_COMPARE_SAMPLES = 1 << 20  # map pixels compared at most, on an odd stride (so on pixel centres)
DTM_COMPARE_MIN_SAMPLES = 100  # fewer in common is no evidence either way


def check_dtm_of_map(map_path: Path, grid: Grid, box: PixelBox, elevation: Elevation, dtm) -> None:
    """Refuse a --dtm (`elevation`) whose shape disagrees with the map's own depth (a rendered map's
    <name>_depth.tif with z_top) over `box`, the part of the map localization reads: it is of another
    site, and would give a wrong pose with high confidence. A datum offset alone is no disagreement."""
    depth = MapFiles(map_path).depth
    z_top = sidecar_z_top(map_sidecar(map_path))
    if dtm is None or z_top is None or not depth.exists():
        return
    try:
        own = DepthElevation(depth, grid, z_top)
    except UserError:  # a depth off the map's grid: nothing to compare, and --dtm replaces it
        return
    area = box.grid(grid)
    k = math.ceil(math.sqrt(area.width * area.height / DTM_COMPARE_SAMPLES))
    k += 1 - k % 2
    off = k // 2  # pixel off + i*k is the centre of pixel i of the grid k times coarser
    coarse = Grid(area.x0, area.y0, area.res * k, len(range(off, area.width, k)), len(range(off, area.height, k)),
                  area.crs)
    rows = k * max(1, (1 << 22) // (k * area.width))  # depth read in bands of ~4 Mpx to bound memory
    mine = np.concatenate([own.window(area.window(0, r, area.width, min(rows, area.height - r)))[off::k, off::k]
                           for r in range(0, area.height, rows)])
    theirs = elevation.window(coarse)
    ok = np.isfinite(mine) & np.isfinite(theirs)
    if ok.sum() < DTM_COMPARE_MIN_SAMPLES:
        return
    diff = theirs[ok] - mine[ok]
    rms = float(np.sqrt(np.mean((diff - np.median(diff)) ** 2)))
    relief = float(np.sqrt(np.mean((mine[ok] - np.median(mine[ok])) ** 2)))
    bound = max(DTM_DISAGREE_FLOOR_M, DTM_DISAGREE_RELIEF_FRACTION * relief)
    if rms > bound:
        raise UserError(f"--dtm {dtm} disagrees with the map's own depth ({depth.name}) by {rms:.1f} m RMS (the "
                        f"same site's DTM agrees within ~{bound:.1f} m here): is it of another site? drop --dtm "
                        "to use the map's depth")


# ------------------------------------------------------------------------------------- the suns

@dataclass
class RelightSuns:
    """The two suns of a relight (elevation, compass azimuth; degrees) and where each came from."""

    map_sun: tuple[float, float]
    map_from: str
    query_sun: tuple[float, float]
    query_from: dict

    def to_dict(self) -> dict:
        """The result's record of them."""
        return {"map_sun": {"elevation_deg": self.map_sun[0], "azimuth_deg": self.map_sun[1], "source": self.map_from},
                "query_sun": {"elevation_deg": self.query_sun[0], "azimuth_deg": self.query_sun[1], **self.query_from}}


def relight_suns(relight: bool, map_sun, query_sun, inputs: Inputs, rcfg: RelightConfig,
                 matcher_takes_sun: bool = False) -> RelightSuns | None:
    """Both suns when relighting with `rcfg` (None otherwise); a sun given without relight is refused, not
    ignored, unless it is the query's and the matcher takes it (`matcher_sun`)."""
    if not relight:
        if map_sun is not None:
            raise UserError("a map sun is only used to relight the map: add --relight")
        if query_sun is not None and not matcher_takes_sun:
            raise UserError("a query sun is only used to relight the map (add --relight) or by Geo-LoFTR "
                            "weights that shade the DTM by it")
        return None
    rcfg.validate()
    msun, msun_from = resolve_map_sun(inputs.map_path, map_sun)
    qsun, qsun_from = resolve_query_sun(query_sun, inputs.query_path, inputs.grid)
    return RelightSuns(msun, msun_from, qsun, qsun_from)


def matcher_sun(needs_sun: bool, suns: RelightSuns | None, query_sun, inputs: Inputs, weights: str | None
                ) -> tuple[tuple[float, float], dict] | None:
    """The flight's sun for a matcher that shades the DTM by it (the relight's, else found as
    `resolve_query_sun` finds it); None for any other matcher."""
    if not needs_sun:
        return None
    if suns is not None:
        return suns.query_sun, suns.query_from
    return resolve_query_sun(query_sun, inputs.query_path, inputs.grid,
                             needed_by=f"{weights}: these weights shade the DTM by the flight's sun, so they need it")


def resolve_map_sun(map_path: str | os.PathLike, map_sun=None) -> tuple[tuple[float, float], str]:
    """The map's acquisition sun (elevation, compass azimuth; degrees) and where it came from."""
    if map_sun is not None:
        return check_sun(map_sun, "--map-sun"), "given"
    return required_map_sun(map_path), f"metadata of {map_path}"


def resolve_query_sun(query_sun, query_path: str | os.PathLike | None, grid: Grid,
                      needed_by: str = "relighting needs the flight's sun") -> tuple[tuple[float, float], dict]:
    """The flight's sun (elevation, compass azimuth; degrees) and where it came from.

    query_sun: (EL, AZ); or a time, {"utc": ISO 8601} or {"date": YYYY-MM-DD, "lmst": HH:MM[:SS]}, through
    Mars24 at the map's centre; or None: the "sun" block of the query's render JSON (QUERY.json).
    needed_by: what the refusal says needs it, when there is none.
    """
    if isinstance(query_sun, dict):
        return _sun_from_time(query_sun, grid)
    if query_sun is not None:
        return check_sun(query_sun, "--query-sun"), {"source": "given"}
    side = None if query_path is None else sidecar_of(query_path)
    if side is not None and side.is_file():
        try:
            meta = read_json(side)
        except ValueError as exc:
            raise UserError(f"{side}: not valid JSON ({exc})") from None
        sun = meta.get("sun") if isinstance(meta, dict) else None
        if isinstance(sun, dict) and "elevation_deg" in sun and "azimuth_deg" in sun:
            return (check_sun((sun["elevation_deg"], sun["azimuth_deg"]), f"{side} sun"),
                    {"source": f"query render json {side}"})
        if isinstance(sun, dict):
            lacks = " and ".join(k for k in ("elevation_deg", "azimuth_deg") if k not in sun)
            raise UserError(f"{needed_by}: {side}'s sun block lacks {lacks}; complete it or give --query-sun EL,AZ, "
                            "--utc, or --date with --lmst")
    where = "" if side is None else f" ({side.name} has no sun block)" if side.is_file() else f" (there is no {side.name})"
    raise UserError(f"{needed_by}: give --query-sun EL,AZ, --utc, or --date with --lmst{where}")


def sun_change(map_path: str | os.PathLike, query_path: str | os.PathLike, query_sun=None
               ) -> tuple[tuple[float, float], tuple[float, float], float] | None:
    """The map's sun, the flight's sun (`query_sun` (EL, AZ) where a run used one, else the query's
    metadata) and the angle between their directions (degrees), as `relight_suns` would find them;
    None where either is unknown."""
    try:
        msun, _ = resolve_map_sun(map_path)
        qsun = tuple(query_sun) if query_sun is not None else resolve_query_sun(None, query_path, None)[0]
    except UserError:
        return None
    return msun, qsun, sun_angle_deg(msun, qsun)


def _sun_from_time(when: dict, grid: Grid) -> tuple[tuple[float, float], dict]:
    unknown = sorted(set(when) - {"utc", "date", "lmst"})
    if unknown:
        raise UserError(f"query sun time: unknown keys {unknown}; give {{'utc': ...}} or {{'date': ..., 'lmst': ...}}")
    lat, lon = (float(v) for v in grid.crs.to_latlon(*grid.center))
    sun = daytime_sun(lat, lon, utc=when.get("utc"), date=when.get("date"), lmst=when.get("lmst"),
                      where=f", {lat:.3f} N {lon:.3f} E, the map's centre")
    return (check_sun(sun.el_az, "query sun"),
            {"source": "mars24", "utc": sun.when["utc"], "lmst": sun.when["lmst"], "lat_deg": lat, "lon_east_deg": lon})
