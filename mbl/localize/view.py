"""The second look: the map seen from the pose just found, matched once more.

The first pass matches the query against north-up map windows cut on a fixed grid: each window shows part
of the footprint at about the query's scale, so under a moved sun a few percent of the matches survive,
and from 20-50 inliers a nadir view's tilt trades against its position (1-3 m at 130 m for a degree).
With a pose in hand, every pixel of the prepared query can be cast onto the elevation and the map (or
its relit area) sampled there: a view of the map in the query's own geometry, framed as the query is.
The same matcher on that one pair finds its matches near where they should be, far more of them, and
PnP on those gives the pose again. Matches farther than `view_radius_px` from where the pose puts them
are dropped, so a wrong place finds little to agree with it: from 44 starts 9-59 m off, the second look
found no pose in 37, corrections in 4 and wrong poses from at most 13 inliers in 3, under the
`view_min_inliers` a pose needs to replace the first (docs/results.md). A pose whose view matched well
but gives no pose is refused (`disagreement`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geoloftr.preprocess import to_uint8, window_depth
from martian_cli.frames import Grid, PinholeCamera
from martian_cli.geotiff import Raster, read_geotiff
from martian_cli.site import sample_pixels

from ..acceptance import position_covariance
from ..geometry import Elevation, PnPResult, intersect_terrain
from ..gravity_pnp import solve_pnp_gravity
from ..matchers import Matcher
from ..search import PixelBox
from .config import LocalizeConfig
from .pose import free_pose
from .query import PreparedQuery

CAST_STEP_PX = 2  # rays cast every this many prepared pixels; the lookups between are bilinear
FOOTPRINT_MARGIN_M = 20.0  # map read around the first pose's footprint, for its error and the relief


@dataclass
class View:
    """The second look's outcome: `pnp` is the refined pose (None when it found none)."""

    pnp: PnPResult | None
    num_matches: int
    num_near: int  # of them within view_radius_px of where the first pose puts them
    pts: np.ndarray  # the near matches' world points (N, 3) and original query pixels (N, 2)
    uv: np.ndarray

    def to_dict(self, first_center) -> dict:
        d = {"num_matches": self.num_matches, "num_near": self.num_near,
             "num_inliers": 0 if self.pnp is None or self.pnp.inliers is None else int(self.pnp.inliers.sum())}
        d["first_center_world"] = [float(v) for v in first_center]  # the pose the verdict judged
        if self.pnp is not None and self.pnp.ok:
            d["shift_m"] = round(float(np.linalg.norm(self.pnp.center_world - np.asarray(first_center))), 4)
        return d


def view_up_heading_deg(pnp: PnPResult, cam: PinholeCamera, query: PreparedQuery) -> float:
    """The compass heading of the prepared query's up (its -v axis) on the ground, seen from `pnp` at the
    image centre: where the view's up points, so a sun's azimuth can be turned into the view's frame."""
    d = query.A_inv[:2, :2] @ np.array([0.0, -1.0])  # prepared up, in original query pixels
    ray = np.asarray(pnp.R_world_from_cam) @ np.array([d[0] / cam.fx, d[1] / cam.fy, 0.0])
    return float(np.degrees(np.arctan2(ray[0], ray[1])) % 360.0)


def second_look(pnp: PnPResult, ground_z: float, m: Matcher, map_path, relit: np.ndarray | None, box: PixelBox,
                grid: Grid, elevation: Elevation, intensity, query: PreparedQuery, cam: PinholeCamera,
                cfg: LocalizeConfig, gravity_cam: np.ndarray | None) -> View:
    """Match the query against the map seen from `pnp` and solve again, as the first pass solved
    (`pose.free_pose`; with `gravity_cam` the attitude-aided solver). `ground_z`: the height of the ground the
    first pose sees (its inliers' median); `intensity`: the map's (bits, white) as `to_uint8` takes them;
    `relit`: the relit pixels of `box`, or None to read the map."""
    h, w = query.image.shape[:2]
    sub = _footprint_box(pnp, cam, query, box, grid, ground_z)
    if sub is None:
        return View(None, 0, 0, np.zeros((0, 3)), np.zeros((0, 2)))
    sgrid = sub.grid(grid)
    z = elevation.window(sgrid).astype(np.float32)
    if relit is not None:
        img = relit[sub.r0 - box.r0:sub.r0 - box.r0 + sub.height, sub.c0 - box.c0:sub.c0 - box.c0 + sub.width]
    else:
        img = read_geotiff(map_path, sub.origin_size()).data
    img = to_uint8(img, *intensity)
    col, row = _lookup(pnp, cam, query, Raster(z, sgrid), sgrid, w, h)
    view_z = cv2.remap(z, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    view = cv2.remap(img, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    bad = ~np.isfinite(view_z) | ~query.valid[:h, :w]
    view[bad] = 0
    depth = None
    if m.uses_depth:
        depth = window_depth(np.where(bad, np.nanmedian(view_z[~bad]) if (~bad).any() else 0.0, view_z),
                             elevation.z_top, w, h)
    sun = m.query_sun if m.needs_sun else None
    if sun is not None:  # the view is in the query's frame, not north-up: the sun as its relief must see it
        m.set_query_sun((sun[0], (sun[1] - view_up_heading_deg(pnp, cam, query)) % 360.0))
    try:
        if query.features is not None:
            mt = m.match_windows(query.features, m.encode_windows([view], [depth]))[0]
        else:
            mt = m.match(query.image, view, depth)
    finally:
        if sun is not None:
            m.set_query_sun(sun)
    near = np.linalg.norm(mt.kpts_query - mt.kpts_window, axis=1) <= cfg.view_radius_px
    kw = mt.kpts_window[near]
    c, r = sample_pixels(col, kw[:, 0], kw[:, 1]), sample_pixels(row, kw[:, 0], kw[:, 1])
    lost = ~(np.isfinite(c) & np.isfinite(r))  # rays that met no elevation: off every raster
    c, r = np.where(lost, -1.0, c), np.where(lost, -1.0, r)
    x, y = sgrid.pixel_to_world(c, r)
    pts = np.stack([x, y, sample_pixels(z, c, r)], axis=1)
    uv = mt.kpts_query[near] @ query.A_inv[:2, :2].T + query.A_inv[:2, 2]
    ok = np.isfinite(pts).all(axis=1)
    pts, uv = pts[ok], uv[ok]
    if len(uv) < cfg.min_inliers:
        return View(None, len(mt), int(ok.sum()), pts, uv)
    if gravity_cam is None:
        refined = free_pose(pts, uv, cam, cfg)
    else:
        refined = solve_pnp_gravity(pts, uv, cam, gravity_cam, cfg.tilt_prior_sigma_deg, cfg.ransac_iterations,
                                    cfg.ransac_reproj_px, cfg.min_inliers)
    return View(refined, len(mt), len(uv), pts, uv)


def disagreement(view: View, min_inliers: int) -> str | None:
    """Why the second look contradicts the pose it was made from (None: it does not). It does when the
    view matched the query well (at least twice `min_inliers` matches) and yet gives no pose: a pose
    9-59 m off drew 144-785 matches with 0-22 near where it puts them (docs/results.md). A view that
    barely matched (a relit map DISK+LightGlue finds 5 matches in, from a right pose) says nothing."""
    if (view.pnp is not None and view.pnp.ok) or view.num_matches < 2 * min_inliers:
        return None
    return (f"the second look disagrees: of {view.num_matches} matches with the map seen from the pose, "
            f"{view.num_near} lie near where it puts them, and they give no pose")


def better(first: PnPResult, view: View, min_inliers: int) -> bool:
    """Whether the second look's pose replaces the first: it found one, from at least `min_inliers`
    inliers and more than the first had."""
    if view.pnp is None or not view.pnp.ok:
        return False
    n = int(view.pnp.inliers.sum())
    return n >= min_inliers and n > int(np.count_nonzero(first.inliers))


def refined_fields(view: View, cam: PinholeCamera, cfg: LocalizeConfig, gravity_cam: np.ndarray | None) -> dict:
    """The result's fields the refined pose replaces: its position covariance, from its own inliers."""
    inl = view.pnp.inliers
    cov = position_covariance(view.pnp.R_world_from_cam, view.pnp.center_world, view.pts[inl], view.uv[inl], cam,
                              None if gravity_cam is None else cfg.tilt_prior_sigma_deg, cfg.dtm_sigma_m)
    return {"position_covariance_m2": None if cov is None else [[float(f"{v:.6g}") for v in r] for r in cov]}


def _lookup(pnp: PnPResult, cam: PinholeCamera, query: PreparedQuery, z: Raster, sgrid: Grid, w: int,
            h: int) -> tuple[np.ndarray, np.ndarray]:
    """For every prepared query pixel, the map pixel (col, row of `sgrid`, float32; NaN off the elevation)
    its ray meets: rays cast on a node grid every CAST_STEP_PX pixels, bilinear between nodes."""
    s = CAST_STEP_PX
    jj, ii = np.meshgrid(np.arange(0, w + s, s, dtype=float), np.arange(0, h + s, s, dtype=float))
    uv = (query.A_inv @ np.stack([jj.ravel(), ii.ravel(), np.ones(jj.size)]))[:2].T
    pts = intersect_terrain(cam, pnp.R_world_from_cam, pnp.center_world, uv, z)
    col, row = sgrid.world_to_pixel(pts[:, 0], pts[:, 1])
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32) / s, np.arange(h, dtype=np.float32) / s)  # node k at pixel k*s
    c = cv2.remap(col.reshape(jj.shape).astype(np.float32), gx, gy, cv2.INTER_LINEAR)
    r = cv2.remap(row.reshape(jj.shape).astype(np.float32), gx, gy, cv2.INTER_LINEAR)
    return c, r


def _footprint_box(pnp: PnPResult, cam: PinholeCamera, query: PreparedQuery, box: PixelBox, grid: Grid,
                   ground_z: float) -> PixelBox | None:
    """The part of `box` under the first pose's footprint (on a plane at `ground_z`), plus a margin."""
    h, w = query.image.shape[:2]
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float)
    uv = (query.A_inv @ corners.T)[:2].T
    R, C = np.asarray(pnp.R_world_from_cam, float), np.asarray(pnp.center_world, float)
    rays = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))], 1) @ R.T
    if not np.isfinite(ground_z) or (rays[:, 2] >= 0).any() or C[2] <= ground_z:
        return None  # a view that sees the horizon, or a camera under the ground: nothing to cast
    pts = C + ((ground_z - C[2]) / rays[:, 2])[:, None] * rays
    margin = FOOTPRINT_MARGIN_M + 0.25 * float(np.ptp(pts[:, :2], axis=0).max())
    c0, r0 = grid.world_to_pixel(pts[:, 0].min() - margin, pts[:, 1].max() + margin)
    c1, r1 = grid.world_to_pixel(pts[:, 0].max() + margin, pts[:, 1].min() - margin)
    c0, r0 = max(box.c0, int(np.floor(c0))), max(box.r0, int(np.floor(r0)))
    c1, r1 = min(box.c1, int(np.ceil(c1))), min(box.r1, int(np.ceil(r1)))
    if c1 - c0 < 2 or r1 - r0 < 2:
        return None
    return PixelBox(c0, r0, c1, r1)
