"""The scene the triplet tests share: a renders folder written from the analytic terrain of `test_warp`
(exact ray-cast query depth and image, orthographic maps of the same surface), so the ground truth is
known independently of the code under test, and `make-triplets` in-process (the `renders` and `made`
fixtures of tests/conftest.py are made from it)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter
from test_warp import ORIGIN, height, image_grid, raycast_depth
from typer.testing import CliRunner

from geoloftr.triplet_dataset import TripletDataset
from martian_cli.fileio import write_json
from martian_cli.frames import Grid, PinholeCamera, rotation_from_ypr
from martian_cli.geotiff import write_geotiff
from mbl.cli import app

Z_TOP = 20.0
MAP_GRID = Grid(ORIGIN[0] - 40.0, ORIGIN[1] + 40.0, 0.25, 640, 640)  # 160 m square around the ridge
CAMERA = PinholeCamera(160, 120, 80.0, 80.0, 79.5, 59.5)
SIZE = "160x120"
ALT = "30,45"
QUERIES = {  # id: (local x, local y, altitude, yaw, pitch)
    "q000": (40.0, -40.0, 40.0, 0.0, 0.0),
    "q001": (30.0, -50.0, 35.0, 40.0, 10.0),
    "q002": (55.0, -35.0, 44.0, -70.0, 5.0),
}
MAPS = {"m_el40_az180": (40.0, 180.0), "m_el60_az90": (60.0, 90.0)}
QUERY_SUN = (40.0, 180.0)

_rng = np.random.default_rng(7)
_WAVES = [(_rng.uniform(0.6, 4.0), _rng.uniform(0, np.pi), _rng.uniform(0, 2 * np.pi)) for _ in range(24)]


def albedo(x, y):
    """A smooth random texture on the ground (wavelengths 1.5-10 m), 0..1."""
    lx, ly = np.asarray(x) - ORIGIN[0], np.asarray(y) - ORIGIN[1]
    s = sum(np.sin(k * (np.cos(a) * lx + np.sin(a) * ly) + p) for k, a, p in _WAVES)
    return 0.5 + 0.45 * np.tanh(s / 3.0)


def write_fake_renders(folder):
    """A renders folder as the renderer writes it, with exact analytic content."""
    cols, rows = np.meshgrid(np.arange(MAP_GRID.width), np.arange(MAP_GRID.height))
    gx, gy = MAP_GRID.pixel_to_world(cols, rows)
    truth = (Z_TOP - height(gx, gy)).astype(np.float32)
    product = gaussian_filter(truth, 8.0).astype(np.float32)  # a smoothed DTM, with a hole
    product[500:520, 30:60] = np.nan
    image = np.round(albedo(gx, gy) * 255).astype(np.uint8)
    for name, (el, az) in MAPS.items():
        write_geotiff(folder / "maps" / f"{name}.tif", image, MAP_GRID)
        write_geotiff(folder / "maps" / f"{name}_depth.tif", product, MAP_GRID)
        write_geotiff(folder / "maps" / f"{name}_truth_depth.tif", truth, MAP_GRID)
        write_json(folder / "maps" / f"{name}.json", {"sun": {"elevation_deg": el, "azimuth_deg": az}, "z_top": Z_TOP,
                                                       "grid": MAP_GRID.to_dict()})
    uv = image_grid(CAMERA.width, CAMERA.height)
    for qid, (x, y, alt, yaw, pitch) in QUERIES.items():
        R = rotation_from_ypr(yaw, pitch, 0.0)
        C = np.array([ORIGIN[0] + x, ORIGIN[1] + y, alt])
        depth = raycast_depth(CAMERA, R, C, uv)
        pts = CAMERA.backproject(R, C, uv, depth)
        img = np.round(albedo(pts[:, 0], pts[:, 1]) * 255).astype(np.uint8).reshape(CAMERA.height, CAMERA.width)
        (folder / "queries").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / "queries" / f"{qid}.png"), img)
        np.savez_compressed(folder / "queries" / f"{qid}_depth.npz",
                            depth=depth.reshape(CAMERA.height, CAMERA.width).astype(np.float32))
        write_json(folder / "queries" / f"{qid}.json", {
            "camera": CAMERA.to_dict(), "R_world_from_cam": R.tolist(), "center_world": C.tolist(),
            "sun": {"elevation_deg": QUERY_SUN[0], "azimuth_deg": QUERY_SUN[1]}, "altitude_agl": alt - float(height(C[0], C[1]))})
    write_json(folder / "manifest.json", {"meta": {}, "count": 0, "items": {}})
    return folder


def run_cli(*args):
    return CliRunner().invoke(app, ["make-triplets", *map(str, args)])


BASE = ("--size", SIZE, "--altitude-range", ALT, "--min-overlap", "0.3", "--windows-per-query", "3",
        "--per-file", "4", "--val-fraction", "0.34")


def copy_without(renders, folder, pattern):
    """A copy of the renders folder `renders` in `folder`/renders with the files matching `pattern` removed."""
    import shutil

    copy = folder / "renders"
    shutil.copytree(renders, copy)
    for f in copy.glob(pattern):
        f.unlink()
    return copy


def all_arrays(folder):
    ds = TripletDataset(folder, split="all")
    return ds, [ds.arrays(i) for i in range(len(ds))]
