"""RANSAC-PnP when the camera's gravity direction is known (the vehicle's IMU attitude).

With the down direction known in the camera frame, a pose has four unknowns (heading and position), and
two correspondences fix it (a closed form below; Kukelova et al. 2010 list such solvers). A RANSAC over
pairs finds the pose at inlier ratios where the 6-DoF solver's larger samples almost never come out clean:
pooled over a 1 km search area, a learned matcher under a moved sun sends PnP 7-17% matches within 3 px
of the truth (docs/results.md). The pose is then refined in all six degrees of freedom on its inliers,
the attitude held to the IMU's within its standard deviation, so a noisy IMU does not override the image.

Without an IMU the same pairs still help a camera that looks about straight down (a helicopter's
navigation camera): `solve_pnp_level_seed` takes the level camera's best pose at a looser threshold as
the seed of a six-degree-of-freedom refinement with no attitude term.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import least_squares

from martian_cli.frames import PinholeCamera

from .geometry import PnPResult, local_frame, pnp_inputs, pnp_result

DOWN = np.array([0.0, 0.0, -1.0])
NADIR_GRAVITY = np.array([0.0, 0.0, 1.0])  # gravity in the frame of a camera looking straight down (its +z)
_CHUNK = 256  # hypotheses scored at once (memory: CHUNK x matches x 3 floats)


def imu_tilt_reading(pitch_deg: float, roll_deg: float, sigma_deg: float, seed) -> tuple[float, float]:
    """What an IMU reports of a camera's (pitch, roll): the truth plus Gaussian noise of `sigma_deg` per
    axis, from the stream `seed` (any numpy seed: the bench and `fly` fix theirs so reruns agree)."""
    dp, dr = np.random.default_rng(seed).normal(0.0, sigma_deg, 2)
    return float(pitch_deg + dp), float(roll_deg + dr)


def _rot_z(theta: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations about world up by theta (radians, counterclockwise seen from above)."""
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(theta), np.ones_like(theta)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def level_rotation(gravity_cam: np.ndarray) -> np.ndarray:
    """A world-from-camera rotation that takes `gravity_cam` to world down; every pose that agrees with the
    gravity direction is rot_z(heading) @ this."""
    g = np.asarray(gravity_cam, dtype=np.float64)
    g = g / np.linalg.norm(g)
    v, c = np.cross(g, DOWN), float(g @ DOWN)
    s = float(np.linalg.norm(v))
    if s < 1e-12:  # already down, or straight up (then half a turn about x)
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1.0 - c) / s**2)


def two_point_poses(X1, X2, d1, d2) -> tuple[np.ndarray, np.ndarray]:
    """Every (heading theta, centre C) with X_i = C + lam_i rot_z(theta) d_i and lam_i > 0, for rows of world
    points X1, X2 [N, 3] and their rays d1, d2 [N, 3] in the levelled camera frame (up to two per row)."""
    dX = X1 - X2
    # heights: dX_z = l1 d1_z - l2 d2_z, so l2 = a l1 + b
    a, b = d1[:, 2] / d2[:, 2], -dX[:, 2] / d2[:, 2]
    # a rotation about up keeps horizontal lengths: |dX_h| = |l1 d1_h - l2 d2_h| = |l1 p + q|
    p, q = d1[:, :2] - a[:, None] * d2[:, :2], -b[:, None] * d2[:, :2]
    A, B = (p * p).sum(1), 2.0 * (p * q).sum(1)
    C0 = (q * q).sum(1) - (dX[:, :2] ** 2).sum(1)
    disc = B * B - 4.0 * A * C0
    root = np.sqrt(np.maximum(disc, 0.0))
    thetas, centres = [], []
    for sign in (1.0, -1.0):
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = (-B + sign * root) / (2.0 * A)
        l2 = a * l1 + b
        v = l1[:, None] * p + q  # the horizontal offset between the points, in the levelled camera's heading
        theta = np.arctan2(dX[:, 1], dX[:, 0]) - np.arctan2(v[:, 1], v[:, 0])
        ok = (disc >= 0) & (A > 1e-12) & (l1 > 0) & (l2 > 0)
        R = _rot_z(theta[ok])
        thetas.append(theta[ok])
        centres.append(X1[ok] - l1[ok, None] * np.einsum("nij,nj->ni", R, d1[ok]))
    return np.concatenate(thetas), np.concatenate(centres)


def _reprojection(R_wc: np.ndarray, C: np.ndarray, X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels of world points X [N, 3] for poses R_wc [M, 3, 3], C [M, 3] -> [M, N, 2] (NaN behind)."""
    Xc = np.einsum("mji,mnj->mni", R_wc, X[None] - C[:, None])
    z = Xc[..., 2:3]
    uv = Xc[..., :2] / np.where(z > 1e-9, z, np.nan)
    return uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def _errors(R_wc, C, X, uv, K) -> np.ndarray:
    e = np.linalg.norm(_reprojection(R_wc, C, X, K) - uv, axis=-1)
    return np.where(np.isfinite(e), e, np.inf)


def _prior_residuals(x, X, uv, K, g, weight):
    R = cv2.Rodrigues(x[:3])[0]
    r = _reprojection(R[None], x[None, 3:], X, K)[0] - uv
    return np.concatenate([np.nan_to_num(r, nan=1e3).ravel(), weight * (R.T @ DOWN - g)])


def _refine(X, uv, K, R_wc, C, g, sigma_deg: float | None, reproj_px: float, inl: np.ndarray, rounds: int = 3):
    """Six degrees of freedom on the inliers (robust, in pixels) plus the attitude prior (radians / sigma;
    sigma None: no prior, the attitude is the image's alone)."""
    weight = 0.0 if sigma_deg is None else 1.0 / np.radians(sigma_deg)
    for _ in range(rounds):
        x0 = np.concatenate([cv2.Rodrigues(R_wc)[0].ravel(), C])
        x = least_squares(_prior_residuals, x0, loss="huber", f_scale=reproj_px,
                          args=(X[inl], uv[inl], K, g, weight)).x
        R_wc, C = cv2.Rodrigues(x[:3])[0], x[3:]
        inl = _errors(R_wc[None], C[None], X, uv, K)[0] <= reproj_px
        if inl.sum() < 4:
            break
    return R_wc, C, inl


def best_gravity_pose(X: np.ndarray, uv: np.ndarray, K: np.ndarray, gravity_cam: np.ndarray, iterations: int,
                      reproj_px: float, seed: int = 0) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """The two-point RANSAC alone: (inliers, R_world_from_cam, centre) of the pose that agrees with the
    gravity direction and explains the most matches (0, None, None when no pair gives a pose)."""
    R0 = level_rotation(gravity_cam)
    rays = np.column_stack([(uv - K[:2, 2]) / np.array([K[0, 0], K[1, 1]]), np.ones(len(uv))]) @ R0.T
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, len(X), (2, iterations))
    i, j = i[i != j], j[i != j]
    theta, C = two_point_poses(X[i], X[j], rays[i], rays[j])
    best = (0, None, None)
    for s in range(0, len(theta), _CHUNK):
        R_wc = _rot_z(theta[s:s + _CHUNK]) @ R0
        n = (_errors(R_wc, C[s:s + _CHUNK], X, uv, K) <= reproj_px).sum(axis=1)
        k = int(np.argmax(n))
        if n[k] > best[0]:
            best = (int(n[k]), R_wc[k], C[s + k])
    return best


def solve_pnp_gravity(pts_world: np.ndarray, uv: np.ndarray, camera: PinholeCamera, gravity_cam: np.ndarray,
                      sigma_deg: float, iterations: int = 1000, reproj_px: float = 1.5, min_inliers: int = 12,
                      seed: int = 0) -> PnPResult:
    """Two-point RANSAC with the camera's gravity direction `gravity_cam` (unit, camera frame; from the
    IMU, good to about `sigma_deg`), then the refinement above. Seeded: the same matches give the same pose."""
    pts_world, uv, short = pnp_inputs(pts_world, uv, min_inliers)
    if short:
        return short
    origin, X = local_frame(pts_world)
    K = camera.K
    g = np.asarray(gravity_cam, dtype=np.float64) / np.linalg.norm(gravity_cam)
    best_n, R_best, C_best = best_gravity_pose(X, uv, K, g, iterations, reproj_px, seed)
    if R_best is None or best_n < min_inliers:
        return PnPResult(False, f"gravity RANSAC-PnP found only {best_n} inliers of {len(uv)} matches "
                                f"(need {min_inliers})")
    inl = _errors(R_best[None], C_best[None], X, uv, K)[0] <= reproj_px
    R_wc, C, inl = _refine(X, uv, K, R_best, C_best, g, sigma_deg, reproj_px, inl)
    if inl.sum() < min_inliers:
        return PnPResult(False, f"only {int(inl.sum())} inliers after refinement (need {min_inliers})")
    return pnp_result(R_wc, C + origin, pts_world, inl, _errors(R_wc[None], C[None], X, uv, K)[0])


def solve_pnp_level_seed(pts_world: np.ndarray, uv: np.ndarray, camera: PinholeCamera, seed_px: float,
                         iterations: int = 1000, reproj_px: float = 1.5, min_inliers: int = 12,
                         seed: int = 0) -> PnPResult:
    """Six-DoF PnP without an IMU for a camera that looks about straight down: the two-point RANSAC of a
    level camera, at the looser threshold `seed_px`, finds the matches that agree with one pose (a tilt
    of 15 deg moves a 640 px query's points by a few pixels once heading and position absorb it); the
    pose is then refined in all six degrees of freedom, with no attitude term, as the threshold halves
    down to `reproj_px`. cv2's RANSAC draws four or more matches at a time, which at the 2-5% inlier
    ratios of a learned matcher under a moved sun almost never come out clean (docs/results.md, session 11)."""
    pts_world, uv, short = pnp_inputs(pts_world, uv, min_inliers)
    if short:
        return short
    origin, X = local_frame(pts_world)
    K = camera.K
    n, R_wc, C = best_gravity_pose(X, uv, K, NADIR_GRAVITY, iterations, seed_px, seed)
    if R_wc is None or n < min_inliers:
        return PnPResult(False, f"RANSAC-PnP found only {n} inliers of {len(uv)} matches (need {min_inliers})")
    threshold = seed_px
    while True:
        inl = _errors(R_wc[None], C[None], X, uv, K)[0] <= threshold
        R_wc, C, inl = _refine(X, uv, K, R_wc, C, NADIR_GRAVITY, None, threshold, inl, rounds=2)
        if threshold <= reproj_px or inl.sum() < 4:
            break
        threshold = max(reproj_px, threshold / 2)
    if inl.sum() < min_inliers:
        return PnPResult(False, f"only {int(inl.sum())} inliers after refinement (need {min_inliers})")
    return pnp_result(R_wc, C + origin, pts_world, inl, _errors(R_wc[None], C[None], X, uv, K)[0])
