"""Elevation under the map, back-projection of map pixels, ray casting and RANSAC-PnP."""

from __future__ import annotations

import json

import numpy as np
import pytest

from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from martian_cli.frames import MARTIAN_CAMERA, Grid, MarsCRS, rotation_from_ypr
from martian_cli.geotiff import Raster, write_geotiff
from mbl.geometry import DepthElevation, DtmElevation, backproject_map, intersect_terrain, open_elevation, solve_pnp

CRS = MarsCRS(lat_ts_deg=18.4, lon0_deg=77.45)
Y_TOP = 1_090_000.0  # a real map's northing is ~1e6 m: PnP must stay well conditioned there


def plane(x, y):
    """A tilted plane: bilinear resampling reproduces it exactly."""
    return -1500.0 + 0.05 * (x + 100.0) - 0.03 * (y - Y_TOP)


@pytest.fixture
def map_grid():
    return Grid(-100.0, Y_TOP, 0.25, 800, 600, CRS)  # 200 m x 150 m


@pytest.fixture
def dtm_path(tmp_path):
    g = Grid(-110.0, Y_TOP + 10.0, 1.0, 220, 170, CRS)  # 1 m/post, a little larger than the map
    x, _ = g.pixel_to_world(np.arange(g.width), 0)
    _, y = g.pixel_to_world(0, np.arange(g.height))
    z = plane(x[None, :], y[:, None]).astype(np.float32)
    return write_geotiff(tmp_path / "dtm.tif", z, g)


def test_dtm_is_resampled_onto_map_windows(map_grid, dtm_path):
    elev = DtmElevation(dtm_path, map_grid, map_grid.bounds)
    w = map_grid.window(100, 50, 64, 48)
    z = elev.window(w)
    x, _ = w.pixel_to_world(np.arange(64), 0)
    _, y = w.pixel_to_world(0, np.arange(48))
    np.testing.assert_allclose(z, plane(x[None, :], y[:, None]), atol=1e-3)
    assert elev.source == f"dtm:{dtm_path}"
    assert elev.z_top == np.ceil(plane(109.5, Y_TOP - 159.5) + 1.0)  # the renderer's rule: top post + 1 m


def test_a_dtms_speckle_holes_are_filled_and_a_large_hole_stays(tmp_path, map_grid):
    """A stereo DTM with 3% of its posts missing at random: without the fill, bilinear resampling spreads
    each hole over the map pixels around it (about 12% of them) and every window is skipped."""
    g = Grid(-110.0, Y_TOP + 10.0, 1.0, 220, 170, CRS)
    x, _ = g.pixel_to_world(np.arange(g.width), 0)
    _, y = g.pixel_to_world(0, np.arange(g.height))
    z = plane(x[None, :], y[:, None]).astype(np.float32)
    rng = np.random.default_rng(3)
    z[rng.random(z.shape) < 0.03] = np.nan
    z[100:130, 60:100] = np.nan  # a 30 x 40 m hole: no elevation there, honestly
    elev = DtmElevation(write_geotiff(tmp_path / "dtm.tif", z, g), map_grid, map_grid.bounds)
    w = map_grid.window(0, 0, 400, 300)  # the north-west quarter, away from the large hole
    zw = elev.window(w)
    xw, _ = w.pixel_to_world(np.arange(400), 0)
    _, yw = w.pixel_to_world(0, np.arange(300))
    assert np.isfinite(zw).all()
    np.testing.assert_allclose(zw, plane(xw[None, :], yw[:, None]), atol=0.06)  # within a post's slope
    hole = elev.window(map_grid.window(4 * 55, 4 * 95, 4 * 30, 4 * 20))  # inside the large hole
    assert np.isnan(hole).all()


def test_dtm_in_another_crs_is_refused(tmp_path, map_grid):
    g = Grid(-110.0, Y_TOP + 10.0, 1.0, 220, 170, MarsCRS(lat_ts_deg=-5.0))
    path = write_geotiff(tmp_path / "other.tif", np.zeros((170, 220), np.float32), g)
    with pytest.raises(UserError, match="another CRS"):
        DtmElevation(path, map_grid, map_grid.bounds)


def test_dtm_not_covering_the_search_area_is_refused(tmp_path, map_grid):
    g = Grid(5000.0, Y_TOP, 1.0, 50, 50, CRS)
    path = write_geotiff(tmp_path / "far.tif", np.zeros((50, 50), np.float32), g)
    with pytest.raises(UserError, match="does not cover"):
        DtmElevation(path, map_grid, map_grid.bounds)


def test_map_depth_sibling_gives_elevation_z_top_minus_depth(tmp_path, map_grid):
    depth = np.full(map_grid.shape, 12.5, np.float32)
    depth[0, 0] = np.nan
    write_geotiff(tmp_path / "m.tif", np.zeros(map_grid.shape, np.uint8), map_grid)
    write_geotiff(tmp_path / "m_depth.tif", depth, map_grid)
    write_json(tmp_path / "m.json", {"z_top": -1480.0, "sun": {}})
    elev = open_elevation(tmp_path / "m.tif", map_grid, map_grid.bounds)
    assert isinstance(elev, DepthElevation) and elev.z_top == -1480.0
    z = elev.window(map_grid.window(0, 0, 4, 4))
    assert np.isnan(z[0, 0]) and np.allclose(z[1:, 1:], -1492.5)


def test_map_depth_without_z_top_asks_for_a_dtm(tmp_path, map_grid):
    write_geotiff(tmp_path / "m.tif", np.zeros(map_grid.shape, np.uint8), map_grid)
    write_geotiff(tmp_path / "m_depth.tif", np.ones(map_grid.shape, np.float32), map_grid)
    with pytest.raises(UserError, match="--dtm"):
        open_elevation(tmp_path / "m.tif", map_grid, map_grid.bounds)
    (tmp_path / "m.json").write_text(json.dumps({"sun": {}}))
    with pytest.raises(UserError, match="z_top"):
        open_elevation(tmp_path / "m.tif", map_grid, map_grid.bounds)


def test_map_without_any_elevation_asks_for_a_dtm(tmp_path, map_grid):
    write_geotiff(tmp_path / "m.tif", np.zeros(map_grid.shape, np.uint8), map_grid)
    with pytest.raises(UserError, match="pass --dtm"):
        open_elevation(tmp_path / "m.tif", map_grid, map_grid.bounds)


def test_backprojection_puts_map_pixels_on_the_ground(map_grid, dtm_path):
    w = map_grid.window(200, 100, 100, 80)
    elev = DtmElevation(dtm_path, map_grid, map_grid.bounds).window(w)
    uv = np.array([[0.0, 0.0], [10.5, 20.25], [99.0, 79.0], [150.0, 10.0]])
    pts = backproject_map(w, elev, uv)
    x, y = w.pixel_to_world(uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(pts[:3, :2], np.stack([x, y], 1)[:3])
    np.testing.assert_allclose(pts[:3, 2], plane(x[:3], y[:3]), atol=1e-3)
    assert np.isnan(pts[3, 2])  # outside the window: unknown, not extrapolated


def test_rays_meet_the_terrain(map_grid, dtm_path):
    elev = DtmElevation(dtm_path, map_grid, map_grid.bounds)
    terrain = Raster(elev.window(map_grid), map_grid)
    R = rotation_from_ypr(25.0, 8.0, -3.0)
    C = np.array([0.0, Y_TOP - 75.0, -1460.0])  # 33 m above the ground
    uv = np.array([[0.0, 0.0], [319.5, 239.5], [600.0, 400.0]])
    pts = intersect_terrain(MARTIAN_CAMERA, R, C, uv, terrain)
    np.testing.assert_allclose(pts[:, 2], plane(pts[:, 0], pts[:, 1]), atol=1e-3)
    back, depth = MARTIAN_CAMERA.project(R, C, pts)
    np.testing.assert_allclose(back, uv, atol=1e-2)
    assert (depth > 0).all()
    far = intersect_terrain(MARTIAN_CAMERA, R, C + [150.0, 0.0, 0.0], uv, terrain)
    assert np.isnan(far).all()  # rays that miss the raster give NaN, not a guess


def pnp_problem(rng, n=300, outliers=0.3, noise_px=0.3):
    cam = MARTIAN_CAMERA
    R = rotation_from_ypr(40.0, 6.0, 2.0)
    C = np.array([3.0, Y_TOP - 70.0, -1380.0])
    x = rng.uniform(-40, 40, n) + C[0]
    y = rng.uniform(-30, 30, n) + C[1]
    pts = np.stack([x, y, plane(x, y) + 2.0 * np.sin(x / 10.0) * np.cos(y / 13.0)], 1)  # gentle relief
    uv, _ = cam.project(R, C, pts)
    uv += rng.normal(0, noise_px, uv.shape)
    bad = rng.random(n) < outliers
    uv[bad] = rng.uniform([0, 0], [cam.width, cam.height], (bad.sum(), 2))
    return cam, R, C, pts, uv, bad


def test_pnp_recovers_the_pose_through_outliers():
    cam, R, C, pts, uv, bad = pnp_problem(np.random.default_rng(0))
    res = solve_pnp(pts, uv, cam)
    assert res.ok, res.reason
    # 0.3 px noise from 115 m: position and tilt trade off by ~0.1 m / 0.05 deg even with the true inliers
    assert np.linalg.norm(res.center_world - C) < 0.3
    angle = np.degrees(np.arccos(np.clip((np.trace(res.R_world_from_cam.T @ R) - 1) / 2, -1, 1)))
    assert angle < 0.15
    assert res.rms_px < 0.6
    assert res.inliers[~bad].mean() > 0.95 and res.inliers[bad].mean() < 0.05


def test_pnp_reports_why_it_failed():
    cam, _, _, pts, uv, _ = pnp_problem(np.random.default_rng(1), n=8)
    res = solve_pnp(pts, uv, cam, min_inliers=12)
    assert not res.ok and "too few matches" in res.reason
    rng = np.random.default_rng(2)
    noise = rng.uniform([0, 0], [cam.width, cam.height], (200, 2))
    res = solve_pnp(pts[rng.integers(0, 8, 200)] + rng.normal(0, 20, (200, 3)), noise, cam)
    assert not res.ok and res.reason


def test_speckle_fill_of_a_raster_without_any_elevation_leaves_it_empty():
    """A DTM window that is all no-data (a few posts under a small search area): nothing to fill from,
    so it stays NaN, and the fill returns."""
    from martian_cli.filters import fill_speckles

    assert np.isnan(fill_speckles(np.full((2, 2), np.nan, np.float32), 4)).all()
