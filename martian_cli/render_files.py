"""The files a render writes (maps/, queries/: the on-disk contracts of DESIGN.md), atomically.

A map's `_depth.tif` is the PRODUCT DTM seen by the map camera (what a vehicle has); `_truth_depth.tif`
is the rendered surface's Z pass (evaluation only). Both: elevation = z_top - depth. Images are the
radiance with auto exposure (`to_gray`) unless the caller brings its own (martian_cli.realism).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import UserError
from .fileio import atomic_path, write_json
from .frames import Grid, PinholeCamera
from .geotiff import write_geotiff
from .layout import map_files, query_files
from .realism import EXPOSURE_LEVEL, EXPOSURE_PERCENTILE, auto_gain
from .sun import Sun

if TYPE_CHECKING:
    from .render import Pose, SiteRenderer


def to_gray(radiance: np.ndarray, bits: int = 8) -> tuple[np.ndarray, dict]:
    """Linear radiance -> 8/16-bit image with auto exposure (a percentile of the frame to a fixed level)."""
    if bits not in (8, 16):
        raise UserError(f"--bits {bits}: images are 8 or 16 bits")
    full = 2 ** bits - 1
    gain = auto_gain(radiance)
    img = np.clip(np.rint(np.nan_to_num(radiance) * (gain * full)), 0, full).astype(np.uint8 if bits == 8 else np.uint16)
    return img, {"mode": "auto", "percentile": EXPOSURE_PERCENTILE, "level": EXPOSURE_LEVEL, "gain": gain,
                 "bits": bits, "definition": "pixel / (2^bits - 1) = gain * radiance [W m^-2 sr^-1], linear"}


_NAME_OK = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")


def check_name(name: str, what: str) -> str:
    if not name or not set(name) <= _NAME_OK or name.startswith("."):
        raise UserError(f"{what} {name!r}: use letters, digits, '_', '-' and '.' only")
    return name


def write_map(out: str | os.PathLike, name: str, renderer: SiteRenderer, sun: Sun, result: dict,
              bits: int = 8, image: tuple[np.ndarray, dict] | None = None) -> list[Path]:
    """maps/<name>.tif, <name>_depth.tif (product DTM), <name>_truth_depth.tif, <name>.json.
    `image`: (pixels, exposure record) made from the radiance elsewhere (martian_cli.realism)."""
    grid: Grid = result["grid"]
    img, exposure = image or to_gray(result["radiance"], bits)
    files = map_files(out, name)
    paths = [files.image, files.depth, files.truth_depth, files.sidecar]
    write_geotiff(paths[0], img, grid)
    write_geotiff(paths[1], result["depth"], grid)
    write_geotiff(paths[2], result["truth_depth"], grid)
    lat, lon = grid.crs.to_latlon(*grid.center)
    write_json(paths[3], {
        "name": name, "site": renderer.site.name, "kind": "map",
        "image": paths[0].name, "depth": paths[1].name, "truth_depth": paths[2].name,
        "camera": {"model": "orthographic", "nadir": True, "north_up": True, "z_top": renderer.z_top},
        "grid": grid.to_dict(), "resolution_m": grid.res, "center_latlon": [float(lat), float(lon)],
        "z_top": renderer.z_top,
        "depth_definition": "float32 metres below z_top: elevation = z_top - depth; NaN = no data",
        "surfaces": {"image": renderer.layers["surface"], "depth": "dtm (product: what localization uses)",
                     "truth_depth": f"{renderer.layers['surface']} (Blender Z pass; evaluation only)",
                     "albedo": renderer.layers["albedo"]},
        "sun": sun.to_dict(),
        "render": {**renderer.render_meta(), "tile_px": result["tile_px"], "mesh_spacing_m": result["mesh_spacing_m"]},
        "exposure": exposure,
    })
    return paths


def write_observation(out: str | os.PathLike, obs_id: str, renderer: SiteRenderer, sun: Sun,
                      cam: PinholeCamera, pose: Pose, result: dict, bits: int = 8,
                      image: tuple[np.ndarray, dict] | None = None) -> list[Path]:
    """queries/<id>.png, <id>_depth.npz (key 'depth'), <id>.json; `image` as in write_map."""
    import cv2

    img, exposure = image or to_gray(result["radiance"], bits)
    files = query_files(out, obs_id)
    paths = [files.image, files.depth, files.sidecar]
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    with atomic_path(paths[0]) as tmp:
        tmp.write_bytes(png.tobytes())
    with atomic_path(paths[1]) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, depth=result["depth"].astype(np.float32))
    crs = renderer.surface.grid.crs
    lat, lon = crs.to_latlon(pose.center_world[0], pose.center_world[1])
    write_json(paths[2], {
        "id": obs_id, "site": renderer.site.name, "kind": "observation",
        "image": paths[0].name, "depth": paths[1].name,
        "camera": cam.to_dict(),
        "R_world_from_cam": np.asarray(pose.R_world_from_cam).tolist(),
        "center_world": [float(v) for v in pose.center_world],
        "altitude_agl": pose.altitude_agl, "ground_elevation": pose.ground_elevation, **pose.attitude,
        "center_latlon": [float(lat), float(lon)], "crs": crs.to_dict(),
        "depth_definition": "float32 metres along the optical axis (OpenCV camera z); NaN = no surface",
        "sun": sun.to_dict(),
        "render": {**renderer.render_meta(), "mesh_spacing_m": result["mesh_spacing_m"]},
        "exposure": exposure,
    })
    return paths
