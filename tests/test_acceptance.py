"""Evidence beside a pose, and a position covariance that says how far a fix can be trusted."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from martian_cli.errors import UserError
from martian_cli.frames import PinholeCamera, rotation_from_ypr
from mbl.acceptance import (
    ACCEPT_LEVELS,
    FEATURES,
    calibration,
    confidence,
    hull_share,
    judge,
    position_covariance,
    runner_up_inliers,
    threshold,
)
from mbl.geometry import solve_pnp

CAM = PinholeCamera(640, 480, 256.0, 256.0, 319.5, 239.5)


def _scene(n=200, seed=0, altitude=100.0):
    rng = np.random.default_rng(seed)
    R = rotation_from_ypr(20.0, 3.0, -2.0)
    C = np.array([1000.0, 2000.0, altitude])
    uv = np.stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n)], 1)
    rays = np.stack([(uv[:, 0] - CAM.cx) / CAM.fx, (uv[:, 1] - CAM.cy) / CAM.fy, np.ones(n)], 1) @ R.T
    ground = rng.uniform(-3.0, 3.0, n)  # relief of a few metres
    t = (ground - C[2]) / rays[:, 2]
    return R, C, C + t[:, None] * rays, uv


def test_covariance_predicts_the_scatter_of_noisy_fixes():
    R, C, pts, uv = _scene()
    rng = np.random.default_rng(1)
    centres, predicted = [], []
    for _ in range(60):
        noisy = uv + rng.normal(0, 0.7, uv.shape)
        pnp = solve_pnp(pts, noisy, CAM, reproj_px=4.0)
        assert pnp.ok
        centres.append(pnp.center_world)
        predicted.append(position_covariance(pnp.R_world_from_cam, pnp.center_world, pts, noisy, CAM))
    empirical = np.cov(np.array(centres).T)
    mean_pred = np.mean(predicted, axis=0)
    ratio = np.diag(empirical) / np.diag(mean_pred)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    assert np.linalg.eigvalsh(mean_pred).min() > 0


def test_the_dtm_term_predicts_the_scatter_of_fixes_on_wrong_dtms():
    """Fixes solved on DTMs off by a random plane (offset and tilt of 1 m at the inliers' RMS radius, as
    stereo DTMs err at the footprint's scale) scatter as the covariance with `dtm_sigma_m` = 1 says;
    without it, the covariance (pixel noise only) is far too small."""
    R, C, pts, uv = _scene(altitude=60.0)
    rng = np.random.default_rng(3)
    xy = pts[:, :2] - pts[:, :2].mean(axis=0)
    radius = np.sqrt((xy**2).sum(axis=1).mean())
    centres, predicted = [], []
    for _ in range(80):
        a, bx, by = rng.normal(0.0, 1.0, 3)
        wrong = pts.copy()
        wrong[:, 2] += a + (bx * xy[:, 0] + by * xy[:, 1]) / radius
        noisy = uv + rng.normal(0, 0.3, uv.shape)
        pnp = solve_pnp(wrong, noisy, CAM, reproj_px=4.0)
        assert pnp.ok
        centres.append(pnp.center_world)
        predicted.append(position_covariance(pnp.R_world_from_cam, pnp.center_world, wrong, noisy, CAM,
                                             dtm_sigma_m=1.0))
    empirical = np.cov(np.array(centres).T)
    ratio = np.diag(empirical) / np.diag(np.mean(predicted, axis=0))
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    pixels_only = position_covariance(pnp.R_world_from_cam, pnp.center_world, wrong, noisy, CAM)
    assert np.trace(pixels_only) < 0.05 * np.trace(empirical)


def test_hull_share_and_runner_up():
    assert hull_share(np.array([[0, 0], [640, 0], [640, 480], [0, 480]], float), 640, 480) == 1.0
    assert hull_share(np.array([[0, 0], [10, 0]], float), 640, 480) == 0.0
    R, C, pts, uv = _scene(n=120)
    # a second, consistent set of matches to another place: the runner-up sees it
    _, C2, pts2, uv2 = _scene(n=60, seed=4)
    pts_all = np.concatenate([pts, pts2 + np.array([300.0, 0.0, 0.0])])
    uv_all = np.concatenate([uv, uv2])
    inl = np.zeros(len(uv_all), bool)
    inl[:120] = True
    assert runner_up_inliers(pts_all, uv_all, inl, CAM, 1.5) >= 50
    rng = np.random.default_rng(2)
    junk = uv_all.copy()
    junk[120:] = rng.uniform(0, 480, (60, 2))
    assert runner_up_inliers(pts_all, junk, inl, CAM, 1.5) < 12
    assert cv2.__version__  # OpenCV's RANSAC is what both use


def test_runner_up_is_sought_as_the_level_seeded_pose_was():
    """A second place (80 matches) hidden among 700 wrong ones: cv2's RANSAC misses it, the level seed (what found
    the first pose when the matches are this poor) does not, so confidence is not inflated."""
    _, _, pts, uv = _scene(n=120)
    _, _, pts2, uv2 = _scene(n=80, seed=4)
    rng = np.random.default_rng(5)
    junk_pts = pts2.mean(axis=0) + np.column_stack([rng.uniform(-300, 300, (700, 2)), rng.normal(0, 2, 700)])
    pts_all = np.concatenate([pts, pts2 + np.array([300.0, 0.0, 0.0]), junk_pts])
    uv_all = np.concatenate([uv, uv2, rng.uniform(0, 480, (700, 2))])
    inl = np.zeros(len(uv_all), bool)
    inl[:120] = True
    assert runner_up_inliers(pts_all, uv_all, inl, CAM, 1.5) < 12
    assert runner_up_inliers(pts_all, uv_all, inl, CAM, 1.5, level_seed_px=12.0) >= 70


# ------------------------------------------------------------------ acceptance and its calibration

def _ev(**kw):
    ev = {"num_inliers": 60, "inlier_ratio": 0.5, "hull_share": 0.4, "reprojection_rms_px": 0.6,
          "windows_with_inliers": 3, "runner_up_inliers": 8, "tilt_deg": 1.0, "altitude_above_ground_m": 120.0,
          "position_sigma_m": 0.2}
    ev.update(kw)
    ev["confidence"] = confidence(ev)
    return ev


@pytest.mark.parametrize("change, words", [
    ({"altitude_above_ground_m": 3.0}, "3.0 m above the ground"),
    ({"altitude_above_ground_m": 900.0}, "900.0 m above the ground"),
    ({"tilt_deg": 50.0}, "tilted 50.0 deg"),
    ({"hull_share": 0.012, "num_inliers": 300, "inlier_ratio": 0.9}, "its inliers span 1.2% of the query"),
    ({"position_sigma_m": 1.75, "num_inliers": 300}, "its position's 1-sigma radius is 1.75 m (at most 1.5 m"),
    ({"position_sigma_m": None}, "its covariance is degenerate"),
])
def test_implausible_poses_are_refused_by_name(change, words):
    reason = judge(_ev(**change), "sift", "permissive")
    assert reason is not None and words in reason


def test_a_pose_outside_the_prior_box_is_refused():
    reason = judge(_ev(), "sift", "permissive", center_world=(500.0, 500.0), prior_box_world=(0, 0, 100, 100))
    assert reason is not None and "outside the prior's search box" in reason


def test_low_confidence_names_its_evidence_and_levels_are_ordered(monkeypatch):
    cal = {"features": list(FEATURES), "model": {"coef": [4.0] + [0] * (len(FEATURES) - 1), "intercept": -4.0 * np.log(30)},
           "levels": {"strict": {"*": 0.9}, "default": {"*": 0.5, "sift": 0.6}, "permissive": {"*": 0.2}}}
    monkeypatch.setattr("mbl.acceptance.calibration", lambda *a: cal)
    weak = _ev(num_inliers=25, runner_up_inliers=20)  # confidence 0.33 under this model
    assert judge(weak, "sift", "permissive") is None
    reason = judge(weak, "sift", "default")
    assert reason.startswith("low confidence 0.33 < 0.60 (default)") and "25 inliers" in reason
    assert threshold("default", "disk-lg") == 0.5 and threshold("strict", "sift") == 0.9
    with pytest.raises(UserError, match="--accept 'loose'"):
        threshold("loose", "sift")


def test_the_shipped_calibration_reads_and_gives_probabilities():
    cal = calibration()
    assert cal["features"] == list(FEATURES) and set(cal["levels"]) == set(ACCEPT_LEVELS)
    strong, weak = _ev(num_inliers=200, runner_up_inliers=5), _ev(num_inliers=9, inlier_ratio=0.05, hull_share=0.01,
                                                                    runner_up_inliers=8, windows_with_inliers=1)
    assert 0.0 <= weak["confidence"] < strong["confidence"] <= 1.0
    for lv in ACCEPT_LEVELS:  # stricter levels never ask for less
        assert threshold("strict", "sift") >= threshold(lv, "sift") >= threshold("permissive", "sift")


def test_an_attitude_prior_is_evidence_and_old_tilt_rows_carry_it():
    """PnP that had to agree with the IMU's gravity is one input of the confidence model; bench rows
    written before the column say it through their +tilt name."""
    from mbl.acceptance import FEATURES, confidence_features
    from mbl.bench.rows import evidence_of

    k = FEATURES.index("attitude prior given (PnP knew gravity)")
    with_prior, without = confidence_features(_ev(attitude_prior=True)), confidence_features(_ev())
    assert with_prior[k] == 1.0 and without[k] == 0.0 and np.array_equal(with_prior[:k], without[:k])
    row = {"matcher": "geoloftr+relight+tilt", "num_inliers": 30, "ev_tilt_deg": 0.1, "position_sigma_m": 0.7}
    assert evidence_of(row)["attitude_prior"] is True and evidence_of(row)["position_sigma_m"] == 0.7
    assert evidence_of({**row, "matcher": "geoloftr+relight"})["attitude_prior"] is False


def test_a_6dof_pose_is_judged_by_its_own_position_sigma_and_an_attitude_removes_the_trade():
    """The covariance's radius is evidence for a pose PnP solved in 6 DoF (a nadir view trades tilt for
    position); given the attitude, the covariance takes the prior in and that input is 0."""
    from mbl.acceptance import FEATURES, confidence_features, position_sigma

    k = FEATURES.index("log(position sigma m + 0.05), 6-DoF poses only")
    assert confidence_features(_ev(position_sigma_m=1.95))[k] == pytest.approx(np.log(2.0))
    assert confidence_features(_ev(position_sigma_m=None))[k] == pytest.approx(np.log(10.05))  # degenerate
    assert confidence_features(_ev(position_sigma_m=1.95, attitude_prior=True))[k] == 0.0
    R, C, pts, uv = _scene(n=60)
    noisy = uv + np.random.default_rng(2).normal(0, 1.0, uv.shape)
    pnp = solve_pnp(pts, noisy, CAM, reproj_px=4.0)
    free = position_covariance(pnp.R_world_from_cam, pnp.center_world, pts, noisy, CAM)
    known = position_covariance(pnp.R_world_from_cam, pnp.center_world, pts, noisy, CAM, tilt_sigma_deg=0.05)
    loose = position_covariance(pnp.R_world_from_cam, pnp.center_world, pts, noisy, CAM, tilt_sigma_deg=90.0)
    assert np.trace(known[:2, :2]) < 0.75 * np.trace(free[:2, :2])  # part of the horizontal slack was tilt
    np.testing.assert_allclose(loose, free, rtol=0.02)  # a prior that says nothing changes nothing
    assert position_sigma(free) == pytest.approx(np.sqrt(np.trace(free)), abs=1e-4) and position_sigma(None) is None
