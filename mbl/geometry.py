"""Map geometry for localization: elevation under the map, back-projection of map pixels, PnP.

A map pixel (col, row) of a north-up orthographic map is the world point (x, y) of its grid and the
elevation z there; its elevation comes from a DTM (any resolution, same CRS, resampled bilinearly,
NaN-aware) or from the map's orthographic depth (`<name>_depth.tif`, z = z_top - depth).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from martian_cli.errors import UserError
from martian_cli.filters import fill_speckles
from martian_cli.frames import Grid, PinholeCamera
from martian_cli.geotiff import Raster, read_dtm_grid, read_geotiff, read_grid
from martian_cli.layout import MapFiles, sidecar_of
from martian_cli.map_sun import read_metadata
from martian_cli.site import resample_to, sample_pixels

# ------------------------------------------------------------------------------------ elevation


class Elevation:
    """Elevation (float32 m, NaN invalid) on any window of the map grid."""

    source: str  # "dtm:<path>" or "depth:<path>", for the output and the cache key
    z_top: float | None  # the map camera's top plane (orthographic depth = z_top - z); None: no valid data

    def window(self, grid: Grid) -> np.ndarray:
        raise NotImplementedError


SPECKLE_POSTS = 4  # a DTM hole of up to this many posts is filled from its neighbours (`fill_speckles`)


class DtmElevation(Elevation):
    """A DTM resampled bilinearly onto map windows; only the part under the search area is read."""

    def __init__(self, path: str | os.PathLike, map_grid: Grid, area_bounds, z_top: float | None = None):
        path = Path(path)
        dtm_grid = read_dtm_grid(path, map_grid)
        xmin, ymin, xmax, ymax = area_bounds
        dx0, dy0, dx1, dy1 = dtm_grid.bounds
        if dx0 >= xmax or dx1 <= xmin or dy0 >= ymax or dy1 <= ymin:
            raise UserError(f"{path}: the DTM (x {dx0:.1f}..{dx1:.1f}, y {dy0:.1f}..{dy1:.1f} m) does not cover "
                            f"the search area (x {xmin:.1f}..{xmax:.1f}, y {ymin:.1f}..{ymax:.1f} m); pass the "
                            "DTM of this map")
        # the DTM posts under the area plus a margin of two posts for the bilinear stencil
        c0, r0 = dtm_grid.world_to_pixel(xmin, ymax)
        c1, r1 = dtm_grid.world_to_pixel(xmax, ymin)
        c0, r0 = max(0, int(np.floor(c0)) - 2), max(0, int(np.floor(r0)) - 2)
        c1, r1 = min(dtm_grid.width, int(np.ceil(c1)) + 3), min(dtm_grid.height, int(np.ceil(r1)) + 3)
        raster = read_geotiff(path, (c0, r0, c1 - c0, r1 - r0), elevation=True)
        # speckle holes filled from their neighbours; holes of more posts stay, and windows over them
        # are skipped (LocalizeConfig.max_invalid_elevation)
        self.raster = Raster(fill_speckles(raster.data.astype(np.float32, copy=False), SPECKLE_POSTS), raster.grid)
        self.path = path
        self.source = f"dtm:{path}"
        self._z_top = z_top

    @property
    def z_top(self) -> float | None:
        """The map camera's z_top (sidecar), else the renderer's rule on the whole DTM: 1 m above its
        highest point, in whole metres; read once, and only by depth-aware matchers."""
        if self._z_top is None:
            z = read_geotiff(self.path, elevation=True).data
            finite = np.isfinite(z)
            if finite.any():
                self._z_top = float(np.ceil(z[finite].max() + 1.0))
        return self._z_top

    def window(self, grid: Grid) -> np.ndarray:
        return resample_to(self.raster, grid)


class DepthElevation(Elevation):
    """The map's own orthographic depth: elevation = z_top - depth."""

    def __init__(self, depth_path: Path, map_grid: Grid, z_top: float):
        depth_grid = read_grid(depth_path)
        if (depth_grid.width, depth_grid.height) != (map_grid.width, map_grid.height) or \
                abs(depth_grid.x0 - map_grid.x0) > 1e-3 * map_grid.res or \
                abs(depth_grid.y0 - map_grid.y0) > 1e-3 * map_grid.res:
            raise UserError(f"{depth_path}: the depth is not on the map's grid; pass the map's DTM with --dtm")
        self.path = depth_path
        self.map_grid = map_grid
        self.source = f"depth:{depth_path}"
        self.z_top = z_top

    def window(self, grid: Grid) -> np.ndarray:
        c0 = int(round((grid.x0 - self.map_grid.x0) / self.map_grid.res))
        r0 = int(round((self.map_grid.y0 - grid.y0) / self.map_grid.res))
        depth = read_geotiff(self.path, (c0, r0, grid.width, grid.height)).data.astype(np.float32)
        return np.float32(self.z_top) - depth


def map_sidecar(map_path: str | os.PathLike) -> dict | None:
    """The renderer's `<name>.json` beside `<name>.tif`, or None."""
    p = sidecar_of(map_path)
    return read_metadata(p) if p.exists() else None  # a damaged one: the line every command gives


def sidecar_z_top(meta: dict | None) -> float | None:
    """`z_top` of a map sidecar: at the top level or inside its camera block."""
    if not meta:
        return None
    for block in (meta, meta.get("camera") or {}, meta.get("ortho") or {}):
        if isinstance(block, dict) and block.get("z_top") is not None:
            return float(block["z_top"])
    return None


def open_elevation(map_path: str | os.PathLike, map_grid: Grid, area_bounds,
                   dtm: str | os.PathLike | None = None) -> Elevation:
    """Elevation for a map: `dtm` when given, else the map's `<name>_depth.tif` with `z_top` from its json."""
    meta = map_sidecar(map_path)
    z_top = sidecar_z_top(meta)
    if dtm is not None:
        return DtmElevation(dtm, map_grid, area_bounds, z_top)
    map_path = Path(map_path)
    depth = MapFiles(map_path).depth
    if not depth.exists():
        raise UserError(f"{map_path}: no elevation: pass --dtm DTM.tif (the map has no {depth.name} beside it)")
    if z_top is None:
        raise UserError(f"{map_path}: {depth.name} needs z_top from {map_path.stem}.json to give elevation, "
                        "and none was found; pass --dtm DTM.tif")
    return DepthElevation(depth, map_grid, z_top)


# ---------------------------------------------------------------------------- back-projection


def backproject_map(grid: Grid, elevation: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Map pixels (N, 2) of `grid` (fractional col, row) -> world points (N, 3); z is NaN where unknown."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    x, y = grid.pixel_to_world(uv[:, 0], uv[:, 1])
    z = sample_pixels(elevation, uv[:, 0], uv[:, 1])
    return np.stack([x, y, z], axis=1)


def intersect_terrain(camera: PinholeCamera, R_world_from_cam, center_world, uv, elevation: Raster,
                      iterations: int = 30) -> np.ndarray:
    """Where the rays of pixels `uv` (N, 2) meet the terrain (N, 3); NaN where a ray leaves the raster.

    Fixed-point iteration on the ray parameter: exact on flat ground, converging for the gentle slopes
    a nadir-looking camera sees (slope times off-nadir tangent well below 1).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    R = np.asarray(R_world_from_cam, dtype=np.float64)
    C = np.asarray(center_world, dtype=np.float64)
    rays = np.stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy,
                     np.ones(len(uv))], axis=1) @ R.T
    z = np.full(len(uv), float(np.nanmedian(elevation.data)))
    for _ in range(iterations):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z - C[2]) / rays[:, 2]
        pts = C + t[:, None] * rays
        col, row = elevation.grid.world_to_pixel(pts[:, 0], pts[:, 1])
        lost = ~(np.isfinite(col) & np.isfinite(row))  # a ray that left the raster stays lost (NaN)
        z_new = sample_pixels(elevation.data, np.where(lost, -1.0, col), np.where(lost, -1.0, row))
        with np.errstate(invalid="ignore"):
            done = not (np.abs(z_new - z) > 1e-4).any()
        z = z_new
        if done:
            break
    pts[:, 2] = z
    pts[~np.isfinite(z) | (t <= 0)] = np.nan
    return pts


# ------------------------------------------------------------------------------------------ PnP


@dataclass
class PnPResult:
    ok: bool
    reason: str = ""
    R_world_from_cam: np.ndarray | None = None
    center_world: np.ndarray | None = None
    inliers: np.ndarray | None = None  # bool (N,)
    rms_px: float = float("nan")


def solve_pnp(pts_world: np.ndarray, uv: np.ndarray, camera: PinholeCamera, iterations: int = 1000,
              reproj_px: float = 1.5, confidence: float = 0.999, min_inliers: int = 12) -> PnPResult:
    """RANSAC-PnP, then Levenberg-Marquardt refinement on the inliers."""
    pts_world, uv, short = pnp_inputs(pts_world, uv, min_inliers)
    if short:
        return short
    origin, obj = local_frame(pts_world)
    K = camera.K
    try:
        found, rvec, tvec, idx = cv2.solvePnPRansac(obj, uv, K, None, iterationsCount=iterations,
                                                    reprojectionError=reproj_px, confidence=confidence,
                                                    flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error as exc:
        return PnPResult(False, f"PnP failed ({exc.err})")
    if not found or idx is None or len(idx) < min_inliers:
        n = 0 if idx is None else len(idx)
        return PnPResult(False, f"RANSAC-PnP found only {n} inliers of {len(uv)} matches (need {min_inliers})")
    inl = np.zeros(len(uv), dtype=bool)
    inl[idx.ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], uv[inl], K, None, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
    inl = err <= reproj_px
    if inl.sum() < min_inliers:
        return PnPResult(False, f"only {int(inl.sum())} inliers after refinement (need {min_inliers})")
    R_cam_from_world, _ = cv2.Rodrigues(rvec)
    R = R_cam_from_world.T
    return pnp_result(R, -R @ tvec.ravel() + origin, pts_world, inl, err)


def pnp_inputs(pts_world, uv, min_inliers: int) -> tuple[np.ndarray, np.ndarray, PnPResult | None]:
    """The matches as float64 arrays, and a failed result when there are too few for any PnP."""
    pts_world = np.asarray(pts_world, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    need = max(6, min_inliers)
    short = PnPResult(False, f"too few matches for PnP ({len(uv)} < {need})") if len(uv) < need else None
    return pts_world, uv, short


def local_frame(pts_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(origin, points less it): map coordinates can be ~1e6 m from the CRS origin, so PnP is solved in a
    local frame for conditioning."""
    origin = pts_world.mean(axis=0)
    return origin, pts_world - origin


def pnp_result(R_world_from_cam: np.ndarray, center: np.ndarray, pts_world: np.ndarray, inl: np.ndarray,
               err: np.ndarray) -> PnPResult:
    """A solved pose with its inliers and RMS, refused when it cannot be a camera over the ground it sees
    (below the matched points, or looking up: a RANSAC artefact, not a pose)."""
    rms = float(np.sqrt(np.mean(err[inl] ** 2)))
    if R_world_from_cam[2, 2] >= 0 or center[2] <= np.median(pts_world[inl, 2]):
        return PnPResult(False, "PnP gave an implausible pose (camera not above the matched ground, "
                                "looking down)", R_world_from_cam, center, inl, rms)
    return PnPResult(True, "", R_world_from_cam, center, inl, rms)
