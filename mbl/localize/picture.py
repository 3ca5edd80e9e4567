"""The picture `--viz` writes: the query beside the window with most inliers, the matches drawn between
them and the query's footprint on the window."""

from __future__ import annotations

import os

import cv2
import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path
from martian_cli.frames import Grid, PinholeCamera
from martian_cli.geotiff import Raster

from ..geometry import Elevation, intersect_terrain
from ..search import Window
from .pose import PoseSolution


def draw_matches(path: str | os.PathLike, image: np.ndarray, cam: PinholeCamera, sol: PoseSolution, grid: Grid,
                 elevation: Elevation) -> None:
    """Query (left) beside the window with most inliers (right): inliers green, other kept matches red,
    and the query footprint on the window in yellow when a pose was found."""
    found, keep, owner_all, inliers, pnp = sol.found, sol.keep, sol.owner_all, sol.inliers, sol.pnp
    owner = sol.owner
    best = int(np.argmax([np.count_nonzero(inliers & (owner == i)) + 1e-3 * np.count_nonzero(owner == i)
                          for i in range(len(found))]))
    f = found[best]
    keep_f = keep[owner_all == best]
    kq, kw, inl = f.uv_query[keep_f], f.matches.kpts_window[keep_f], inliers[owner == best]
    left = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    right = cv2.cvtColor(f.image, cv2.COLOR_GRAY2BGR)
    h = max(left.shape[0], right.shape[0])
    canvas = np.zeros((h, left.shape[1] + right.shape[1], 3), np.uint8)
    canvas[:left.shape[0], :left.shape[1]] = left
    canvas[:right.shape[0], left.shape[1]:] = right
    off = np.array([left.shape[1], 0])
    for (p, q, good) in sorted(zip(kq, kw, inl, strict=True), key=lambda r: r[2]):
        color = (0, 200, 0) if good else (0, 0, 220)
        cv2.line(canvas, tuple(np.round(p).astype(int)), tuple(np.round(q + off).astype(int)), color, 1, cv2.LINE_AA)
    if pnp.ok:
        ground_z = float(np.median(f.pts_world[keep_f][inl, 2])) if inl.any() else float(np.median(f.pts_world[:, 2]))
        poly = _footprint(cam, pnp.R_world_from_cam, pnp.center_world, ground_z, grid, elevation, f.window)
        if poly is not None:
            sx, sy = f.scale
            poly = np.stack([(poly[:, 0] + 0.5) * sx - 0.5, (poly[:, 1] + 0.5) * sy - 0.5], 1) + off
            cv2.polylines(canvas, [np.round(poly).astype(np.int32)], True, (0, 220, 220), 2, cv2.LINE_AA)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), canvas):
            raise UserError(f"{path}: cannot write the picture (use a .png or .jpg name)")


def _footprint(cam: PinholeCamera, R: np.ndarray, C: np.ndarray, ground_z: float, grid: Grid,
               elevation: Elevation, window: Window) -> np.ndarray | None:
    """The query's corners on the terrain, in pixels of `window` (None where the terrain is unknown)."""
    corners = np.array([[0, 0], [cam.width - 1, 0], [cam.width - 1, cam.height - 1], [0, cam.height - 1]], float)
    # a first guess on the plane z = ground_z tells which part of the terrain to read
    rays = np.stack([(corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy, np.ones(4)], 1) @ R.T
    guess = C + ((ground_z - C[2]) / rays[:, 2])[:, None] * rays
    c, r = grid.world_to_pixel(guess[:, 0], guess[:, 1])
    pad = 0.5 * max(c.max() - c.min(), r.max() - r.min()) + 2
    c0, r0 = max(0, int(c.min() - pad)), max(0, int(r.min() - pad))
    c1, r1 = min(grid.width, int(c.max() + pad) + 1), min(grid.height, int(r.max() + pad) + 1)
    if c1 <= c0 + 1 or r1 <= r0 + 1:
        return None
    g = grid.window(c0, r0, c1 - c0, r1 - r0)
    ground = intersect_terrain(cam, R, C, corners, Raster(elevation.window(g), g))
    if not np.isfinite(ground).all():
        return None
    col, row = grid.world_to_pixel(ground[:, 0], ground[:, 1])
    return np.stack([col - window.col0, row - window.row0], 1)

