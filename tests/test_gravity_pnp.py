"""PnP with the gravity direction known (mbl.gravity_pnp): the two-point solver, RANSAC among many wrong
matches, a noisy IMU, the level seed of the 6-DoF solver without one, and the plausibility checks it shares with the 6-DoF solver."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from martian_cli.frames import MARTIAN_CAMERA, gravity_in_camera, rotation_from_ypr
from mbl.geometry import solve_pnp
from mbl.gravity_pnp import level_rotation, solve_pnp_gravity, solve_pnp_level_seed, two_point_poses
from mbl.localize import LocalizeConfig


def _scene(n_right: int, n_wrong: int, noise_px: float = 0.7, seed: int = 0, pitch=3.0, roll=-2.0):
    """Ground points under a camera 120 m up (heading 40 deg), their pixels with `noise_px` of scatter,
    and `n_wrong` matches to random ground points: what a matcher pools over a search area."""
    rng = np.random.default_rng(seed)
    cam, R = MARTIAN_CAMERA, rotation_from_ypr(40.0, pitch, roll)
    C = np.array([1.0e5, 2.0e6, -2400.0])  # far from the CRS origin, as map coordinates are
    uv = rng.uniform([0, 0], [cam.width, cam.height], (n_right, 2))
    rays = np.column_stack([(uv - cam.K[:2, 2]) / cam.K[[0, 1], [0, 1]], np.ones(n_right)]) @ R.T
    ground = -2520.0 + 3.0 * rng.standard_normal(n_right)  # relief of a few metres
    X = C + rays * ((ground - C[2]) / rays[:, 2])[:, None]
    uv = uv + rng.normal(0, noise_px, uv.shape)
    Xw = C[None, :2] + rng.uniform(-500, 500, (n_wrong, 2))
    X = np.vstack([X, np.column_stack([Xw, -2520.0 + 3.0 * rng.standard_normal(n_wrong)])])
    uv = np.vstack([uv, rng.uniform([0, 0], [cam.width, cam.height], (n_wrong, 2))])
    return cam, R, C, X, uv, gravity_in_camera(pitch, roll)


def test_level_rotation_takes_the_cameras_gravity_to_world_down():
    for g in (gravity_in_camera(0.0, 0.0), gravity_in_camera(12.0, -7.0), np.array([0.3, -0.2, 0.9])):
        np.testing.assert_allclose(level_rotation(g) @ (g / np.linalg.norm(g)), [0, 0, -1], atol=1e-12)


def test_two_exact_correspondences_give_the_pose():
    cam, R, C, X, uv, g = _scene(2, 0, noise_px=0.0)
    R0 = level_rotation(g)
    rays = np.column_stack([(uv - cam.K[:2, 2]) / cam.K[[0, 1], [0, 1]], np.ones(2)]) @ R0.T
    theta, centres = two_point_poses(X[:1], X[1:], rays[:1], rays[1:])
    assert np.min(np.linalg.norm(centres - C, axis=1)) < 1e-6


def test_gravity_finds_the_pose_among_92_percent_wrong_matches():
    cam, R, C, X, uv, g = _scene(60, 700)
    res = solve_pnp_gravity(X, uv, cam, g, sigma_deg=0.1, reproj_px=1.5, min_inliers=12)
    assert res.ok, res.reason
    assert np.linalg.norm(res.center_world - C) < 0.3
    assert 45 <= res.inliers.sum() <= 70 and res.inliers[:60].mean() > 0.75
    plain = solve_pnp(X, uv, cam, reproj_px=1.5, min_inliers=12)  # the 6-DoF RANSAC's 4-point samples
    assert not plain.ok or np.linalg.norm(plain.center_world - C) > 0.3


def test_a_noisy_imu_is_corrected_by_the_image():
    """The attitude given 1 deg off, with a 1 deg sigma: the refinement follows the pixels."""
    cam, R, C, X, uv, _ = _scene(300, 100, seed=1)
    g_off = gravity_in_camera(4.0, -2.0)  # the truth is pitch 3, roll -2
    res = solve_pnp_gravity(X, uv, cam, g_off, sigma_deg=1.0, reproj_px=1.5, min_inliers=12)
    assert res.ok, res.reason
    tilt_err = np.degrees(np.arccos(np.clip((res.R_world_from_cam.T @ [0, 0, -1]) @ gravity_in_camera(3.0, -2.0), -1, 1)))
    assert tilt_err < 0.3 and np.linalg.norm(res.center_world - C) < 0.5


def test_same_matches_same_pose_and_too_few_is_a_reason():
    cam, R, C, X, uv, g = _scene(40, 200, seed=2)
    a = solve_pnp_gravity(X, uv, cam, g, 0.2)
    b = solve_pnp_gravity(X, uv, cam, g, 0.2)
    np.testing.assert_array_equal(a.center_world, b.center_world)
    few = solve_pnp_gravity(X[:5], uv[:5], cam, g, 0.2)
    assert not few.ok and "too few matches" in few.reason
    only_wrong = solve_pnp_gravity(X[40:], uv[40:], cam, g, 0.2, min_inliers=12)
    assert not only_wrong.ok and "inliers" in only_wrong.reason


@pytest.mark.parametrize("pitch,roll", [(0.0, 0.0), (15.0, 5.0)])
def test_gravity_in_camera_is_what_the_solver_assumes(pitch, roll):
    cam, R, C, X, uv, g = _scene(200, 0, noise_px=0.0, pitch=pitch, roll=roll)
    res = solve_pnp_gravity(X, uv, cam, g, 0.05, min_inliers=12)
    assert res.ok and np.linalg.norm(res.center_world - C) < 1e-3
    np.testing.assert_allclose(res.R_world_from_cam, R, atol=1e-5)


@pytest.mark.parametrize("pitch,roll", [(0.0, 0.0), (12.0, -8.0)])
def test_level_seed_finds_the_pose_that_six_dof_ransac_misses(pitch, roll):
    """No IMU, 92% wrong matches: cv2's 5-point samples are almost never clean, the level camera's pairs
    are, and a tilt of 14 deg is recovered by the free refinement."""
    cam, R, C, X, uv, _ = _scene(60, 700, pitch=pitch, roll=roll, seed=3)
    plain = solve_pnp(X, uv, cam, reproj_px=1.5, min_inliers=12)
    assert not plain.ok or np.linalg.norm(plain.center_world - C) > 0.3
    res = solve_pnp_level_seed(X, uv, cam, seed_px=12.0, reproj_px=1.5, min_inliers=12)
    assert res.ok, res.reason
    assert np.linalg.norm(res.center_world - C) < 0.5
    cos = (np.trace(res.R_world_from_cam.T @ R) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.5
    assert res.inliers[:60].mean() > 0.75 and res.inliers[60:].mean() < 0.02


def test_level_seed_gives_no_pose_from_wrong_matches_alone():
    cam, R, C, X, uv, _ = _scene(40, 400, seed=4)
    res = solve_pnp_level_seed(X[40:], uv[40:], cam, seed_px=12.0, min_inliers=12)
    assert not res.ok and "inliers" in res.reason


def test_free_pose_takes_the_seeded_pose_unless_it_is_turned_off():
    pose = sys.modules["mbl.localize.pose"]
    cam, R, C, X, uv, _ = _scene(60, 700, pitch=5.0, roll=3.0, seed=5)
    seeded = pose.free_pose(X, uv, cam, LocalizeConfig(min_inliers=12))
    assert seeded.ok and np.linalg.norm(seeded.center_world - C) < 0.5
    plain = pose.free_pose(X, uv, cam, LocalizeConfig(min_inliers=12, level_seed_px=0.0))
    assert not plain.ok or np.linalg.norm(plain.center_world - C) > 0.3
