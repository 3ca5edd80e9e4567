"""A query of a synthetic site made without Blender, for the localizer's tests: rays of a pinhole camera
cast onto the site's true surface, the true albedo read where they land."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from martian_cli.fileio import write_json
from martian_cli.frames import MARTIAN_CAMERA, rotation_from_ypr
from martian_cli.geotiff import read_grid
from martian_cli.site import sample_bilinear
from martian_cli.synth_products import ORTHO_DN_PER_ALBEDO
from mbl.geometry import intersect_terrain


def rotation_error_deg(Ra, Rb) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(Ra).T @ Rb) - 1) / 2, -1, 1))))


def render_query(site, cam, R, C) -> np.ndarray:
    """A nadir-ish view of the site's truth: ray-cast the surface, read the albedo as ortho DN."""
    surface, albedo = site.read("truth_surface"), site.read("truth_albedo")
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    pts = intersect_terrain(cam, R, C, np.stack([u.ravel(), v.ravel()], 1), surface)
    col, row = albedo.grid.world_to_pixel(pts[:, 0], pts[:, 1])
    maps = [np.nan_to_num(a, nan=-10.0).reshape(cam.height, cam.width).astype(np.float32) for a in (col, row)]
    img = cv2.remap(albedo.data.astype(np.float32), maps[0], maps[1], cv2.INTER_LINEAR, borderValue=0.0)
    return np.clip(np.round(img * ORTHO_DN_PER_ALBEDO), 0, 255).astype(np.uint8)


def make_scene(site, folder: Path) -> SimpleNamespace:
    """The site and a query 40 m above it, heading 20 deg, slightly tilted, written into `folder`."""
    cam = MARTIAN_CAMERA
    gx, gy = read_grid(site.path("ortho")).center
    x, y = gx + 3.0, gy + 2.0
    C = np.array([x, y, float(sample_bilinear(site.read("truth_surface"), x, y)) + 40.0])
    R = rotation_from_ypr(20.0, 4.0, -3.0)
    query = folder / "q.png"
    cv2.imwrite(str(query), render_query(site, cam, R, C))
    # the renderer's sidecar shape: the camera block beside the pose
    write_json(folder / "q.json", {"camera": cam.to_dict(), "R_world_from_cam": R.tolist(),
                                   "center_world": C.tolist()})
    return SimpleNamespace(folder=folder, site=site, query=query, map=site.path("ortho"), dtm=site.path("dtm"),
                           cam=cam, R=R, C=C, prior=f"{x + 20.0},{y - 15.0}")
