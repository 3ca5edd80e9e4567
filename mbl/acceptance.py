"""Evidence about a PnP pose beyond its inlier count, and the pose's position covariance.

A navigation filter can live without a fix but not with a wrong one, so `localize` reports, beside the
pose, what a user needs to judge it:
- `evidence`: inlier count and ratio, the share of the query image the inliers span (convex hull), the
  reprojection RMS, how many map windows contribute inliers, the runner-up (inliers of a second
  RANSAC on the matches the pose did not explain: a repetitive or badly lit map offers two poses), the
  camera's height above the ground under it and its tilt from nadir.
- `position_covariance_m2`: the 3x3 covariance of the camera centre from the Gauss-Newton normal
  equations of the reprojection error at the inliers (6 pose parameters), scaled by the residual
  variance: what the pixels alone say, a lower bound when the matches are biased.
"""

from __future__ import annotations

import cv2
import numpy as np

from martian_cli.frames import PinholeCamera


def hull_share(uv: np.ndarray, width: int, height: int) -> float:
    """Area of the convex hull of image points as a share of the image."""
    if len(uv) < 3:
        return 0.0
    hull = cv2.convexHull(np.asarray(uv, np.float32).reshape(-1, 1, 2))
    return float(cv2.contourArea(hull)) / float(width * height)


def runner_up_inliers(pts_world: np.ndarray, uv: np.ndarray, inliers: np.ndarray, camera: PinholeCamera,
                      reproj_px: float, iterations: int = 300) -> int:
    """Inliers of the best pose among the matches the first pose did not explain (0 when too few)."""
    rest = ~inliers
    if rest.sum() < 6:
        return 0
    obj = pts_world[rest] - pts_world[rest].mean(axis=0)
    try:
        found, _, _, idx = cv2.solvePnPRansac(obj, uv[rest].astype(np.float64), camera.K, None,
                                              iterationsCount=iterations, reprojectionError=reproj_px,
                                              confidence=0.99, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return 0
    return int(len(idx)) if found and idx is not None else 0


def _residuals(params: np.ndarray, obj: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Reprojection residuals (2N) of pose params (rvec of R_cam_from_world, centre in the local frame)."""
    R, _ = cv2.Rodrigues(params[:3])
    cam = (obj - params[3:]) @ R.T
    proj = cam[:, :2] / cam[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    return (proj - uv).ravel()


def position_covariance(R_world_from_cam: np.ndarray, center_world: np.ndarray, pts_world: np.ndarray,
                        uv: np.ndarray, camera: PinholeCamera) -> np.ndarray | None:
    """3x3 covariance (m^2) of the camera centre from the inliers' reprojection errors (None when
    the problem is degenerate: fewer than 4 points or a singular normal matrix)."""
    n = len(uv)
    if n < 4:
        return None
    origin = pts_world.mean(axis=0)
    obj = pts_world - origin
    rvec, _ = cv2.Rodrigues(np.asarray(R_world_from_cam, float).T)
    p0 = np.concatenate([rvec.ravel(), np.asarray(center_world, float) - origin])
    r0 = _residuals(p0, obj, uv, camera.K)
    J = np.empty((len(r0), 6))
    for k in range(6):  # central differences: 1e-6 rad, 1 mm
        h = 1e-6 if k < 3 else 1e-3
        d = np.zeros(6)
        d[k] = h
        J[:, k] = (_residuals(p0 + d, obj, uv, camera.K) - _residuals(p0 - d, obj, uv, camera.K)) / (2 * h)
    dof = max(len(r0) - 6, 1)
    sigma2 = float(r0 @ r0) / dof
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        return None
    return cov[3:, 3:]


def pose_evidence(pnp, pts_world: np.ndarray, uv: np.ndarray, owner: np.ndarray, camera: PinholeCamera,
                  reproj_px: float, ground_z: float | None) -> dict:
    """The evidence of the module docstring for a solved pose (`pnp.ok` or a refused one with a pose)."""
    inl = np.asarray(pnp.inliers, bool)
    per_window = np.bincount(owner[inl], minlength=int(owner.max()) + 1) if inl.any() else np.zeros(1, int)
    R = np.asarray(pnp.R_world_from_cam, float)
    tilt = float(np.degrees(np.arccos(np.clip(-R[2, 2], -1.0, 1.0))))  # optical axis vs straight down
    ev = {
        "num_inliers": int(inl.sum()),
        "inlier_ratio": round(float(inl.mean()), 4) if len(inl) else 0.0,
        "hull_share": round(hull_share(uv[inl], camera.width, camera.height), 4),
        "reprojection_rms_px": round(float(pnp.rms_px), 4),
        "windows_with_inliers": int(np.count_nonzero(per_window >= 3)),
        "runner_up_inliers": runner_up_inliers(pts_world, uv, inl, camera, reproj_px),
        "tilt_deg": round(tilt, 3),
        "altitude_above_ground_m": None if ground_z is None else round(float(pnp.center_world[2] - ground_z), 3),
    }
    return ev
