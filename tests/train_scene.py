"""The scene the training tests share: a renders folder of one map of a textured flat plane (orthographic,
exact depth) and nadir-ish perspective queries rendered from it by ray casting: no Blender, exact ground
truth. make_triplets turns it into a triplets folder exactly as for MARTIAN renders (the `train_triplets`
fixture of tests/conftest.py). Also the tiny training run the tests start from and its logged losses."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np

from geoloftr.recipe import TrainConfig
from martian_cli.fileio import write_json
from martian_cli.frames import Grid, PinholeCamera, rotation_from_ypr
from martian_cli.geotiff import write_geotiff

SIZE = 64  # triplet side, pixels
RES = 0.5  # map metres per pixel
Z_TOP, GROUND = 40.0, 10.0  # map camera height and the plane's elevation, metres
QUERIES = [f"q{k:03d}" for k in range(12)]
VAL_FRACTION = 0.1  # holds out q002, q004, q005


def _texture(rng, size: int) -> np.ndarray:
    tex = np.zeros((size, size), np.float32)
    for sigma in (1.0, 3.0, 8.0):
        tex += cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), sigma) * sigma
    return (tex - tex.min()) / (tex.max() - tex.min())


def write_renders(folder: Path, seed: int = 0) -> None:
    """A renders folder (maps/, queries/) of a flat textured plane, as `mars-mbl render dataset` lays it out."""
    rng = np.random.default_rng(seed)
    n = 192
    grid = Grid(x0=0.0, y0=n * RES, res=RES, width=n, height=n)
    tex = _texture(rng, n)
    (folder / "maps").mkdir(parents=True)
    write_geotiff(folder / "maps/m0.tif", (tex * 255).round().astype(np.uint8), grid)
    for suffix in ("_depth", "_truth_depth"):
        write_geotiff(folder / f"maps/m0{suffix}.tif", np.full((n, n), Z_TOP - GROUND, np.float32), grid)
    write_json(folder / "maps/m0.json", {"sun": {"elevation_deg": 60.0, "azimuth_deg": 90.0}, "z_top": Z_TOP})
    cam = PinholeCamera(SIZE, SIZE, 60.0, 60.0, SIZE / 2 - 0.5, SIZE / 2 - 0.5)
    (folder / "queries").mkdir()
    for qid in QUERIES:
        alt = rng.uniform(25, 35)
        R = rotation_from_ypr(rng.uniform(-40, 40), rng.uniform(0, 8))
        C = np.array([rng.uniform(40, 56), rng.uniform(40, 56), GROUND + alt])
        u, v = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
        rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1)
        world = rays @ R.T
        depth = (GROUND - C[2]) / world[..., 2]  # ray parameter = depth along the optical axis
        pts = C + world * depth[..., None]
        col, row = grid.world_to_pixel(pts[..., 0], pts[..., 1])
        img = cv2.remap(tex, col.astype(np.float32), row.astype(np.float32), cv2.INTER_LINEAR)
        cv2.imwrite(str(folder / f"queries/{qid}.png"), (img * 255).round().astype(np.uint8))
        np.savez(folder / f"queries/{qid}_depth.npz", depth=depth.astype(np.float32))
        write_json(folder / f"queries/{qid}.json", {
            "camera": cam.to_dict(), "R_world_from_cam": R.tolist(), "center_world": C.tolist(),
            "sun": {"elevation_deg": 40.0, "azimuth_deg": 180.0}})



def tiny_run(triplets: Path, out: Path, **kw) -> TrainConfig:
    settings = dict(triplets=str(triplets), out=str(out), config="tiny", steps=8, batch=2, lr=2e-3, warmup=2,
                    val_every=4, ckpt_every=2, progress=False)
    return TrainConfig(**(settings | kw))


def losses_of(run: Path) -> dict[int, str]:
    with open(run / "metrics.csv", newline="") as f:
        return {int(r["step"]): r["loss"] for r in csv.DictReader(f)}
