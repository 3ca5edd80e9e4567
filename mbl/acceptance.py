"""Evidence about a PnP pose beyond its inlier count, and the pose's position covariance.

A navigation filter can live without a fix but not with a wrong one, so `localize` reports, beside the
pose, what a user needs to judge it:
- `evidence`: inlier count and ratio, the share of the query image the inliers span (convex hull), the
  reprojection RMS, how many map windows contribute inliers, the runner-up (inliers of a second
  RANSAC on the matches the pose did not explain: a repetitive or badly lit map offers two poses), the
  camera's height above the ground under it, its tilt from nadir, and whether PnP was given the
  attitude (`--tilt-prior`: a pose that must agree with gravity is rarely a chance one), and the
  position's 1-sigma radius from the covariance below (`position_sigma_m`).
- `position_covariance_m2`: the 3x3 covariance of the camera centre from the Gauss-Newton normal
  equations of the reprojection error at the inliers (6 pose parameters), scaled by the residual
  variance, plus the attitude prior when PnP was given one: a lower bound when the matches are biased.
- `confidence`: the probability that the pose is within 5 m of the truth given its evidence, a logistic
  model fitted on benchmark renders under changed suns (`mars-mbl bench accept`, `acceptance.json`).
- Acceptance (`judge`): plausibility (height above the ground in the flight range, tilt, inside the
  prior's box), then the confidence against the chosen level's threshold for the matcher. The level's
  thresholds are calibrated so that at most 1% (default) of the poses marked ok are wrong.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from martian_cli.errors import UserError
from martian_cli.frames import PinholeCamera

from .gravity_pnp import best_gravity_pose, solve_pnp_level_seed

CALIBRATION_FILE = Path(__file__).with_name("acceptance.json")
ACCEPT_LEVELS = ("strict", "default", "permissive")
WRONG_M = 5.0  # a pose farther than this from the truth is a wrong fix (issue 14)
# the calibration's thresholds are per variant name NAME[+relight][+tilt], as `bench` names its runs
RELIGHT_SUFFIX = "+relight"  # matched against the map relit to the query's sun
TILT_SUFFIX = "+tilt"  # PnP given the camera's attitude (an IMU's pitch and roll)
SFS_SUFFIX = "+sfs"  # bench only: relit from a DTM refined by shape from shading (NAME+sfs+relight)


@dataclass(frozen=True)
class Plausibility:
    """What a pose must be whatever its evidence: a camera where a rotorcraft can be, fixed by more than
    a patch of the image."""

    altitude_m: tuple[float, float] = (10.0, 500.0)  # height above the ground under it (what `fly` allows)
    max_tilt_deg: float = 30.0  # optical axis from nadir; MbL images are taken near nadir
    # inliers must span this share of the query: from a patch the pose is ill-conditioned (of 305
    # benchmark poses, 8 of the 21 more than 5 m off fell below 2%, and 1 of the 284 right ones)
    min_hull_share: float = 0.02
    # a 6-DoF pose whose own covariance puts its centre this far off (1-sigma radius, m) cannot promise
    # 5 m: the covariance is a lower bound when relighting or the DTM bias the matches. Of 796 benchmark
    # 6-DoF poses marked ok, the 4 above 1.5 m include 2 wrong ones (5.4 and 8.2 m, site 102) and none
    # within 1 m. With the attitude the covariance takes the prior in; no cap is calibrated for it yet
    max_position_sigma_m: float = 1.5
    # An attitude prior the image contradicts: solved without it, the same matches give this many times
    # the inliers (and at least `min_inliers_margin` more) with a camera more than this far from the prior's
    # gravity. Over 672 benchmark poses with a right prior (0.2 deg noise) the ratio never passed 1.2
    # where the prior's pose had 8 inliers or more; a sign flipped in pitch,roll = 10,5 gives about 4.
    attitude_inlier_ratio: float = 1.5
    min_inliers_margin: int = 12
    max_attitude_disagreement_deg: float = 5.0


def confidence_features(ev: dict) -> np.ndarray:
    """The evidence as the confidence model's inputs (names in FEATURES), all finite."""
    n = float(ev.get("num_inliers") or 0)
    return np.array([
        math.log(max(n, 1.0)),
        float(ev.get("inlier_ratio") or 0.0),
        float(ev.get("hull_share") or 0.0),
        math.log(float(ev.get("reprojection_rms_px") or 0.0) + 0.05),
        math.log((n + 1.0) / (float(ev.get("runner_up_inliers") or 0) + 1.0)),
        math.log(float(ev.get("windows_with_inliers") or 0) + 1.0),
        1.0 if ev.get("attitude_prior") else 0.0,
        # a 6-DoF pose's own position uncertainty: a nadir view trades tilt against position, so many
        # inliers can still leave metres of slack; with the attitude known that trade is gone (0 here)
        0.0 if ev.get("attitude_prior") else math.log(_sigma(ev) + 0.05),
    ])


def _sigma(ev: dict) -> float:
    """The evidence's position sigma (m); a degenerate covariance (None) counts as 10 m."""
    sigma = ev.get("position_sigma_m")
    return 10.0 if sigma is None else float(sigma)


def position_sigma(cov) -> float | None:
    """sqrt(trace) of a position covariance (m): the camera centre's 1-sigma error radius; None with none."""
    return None if cov is None else round(float(np.sqrt(max(np.trace(np.asarray(cov, float)), 0.0))), 4)


FEATURES = ("log inliers", "inlier ratio", "hull share", "log(reprojection RMS px + 0.05)",
            "log((inliers + 1) / (runner-up inliers + 1))", "log(windows with inliers + 1)",
            "attitude prior given (PnP knew gravity)", "log(position sigma m + 0.05), 6-DoF poses only")


@cache
def calibration(path: str = str(CALIBRATION_FILE)) -> dict:
    """The fitted confidence model and each level's thresholds per matcher (written by bench accept)."""
    try:
        cal = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: unreadable acceptance calibration ({exc}); reinstall mars-mbl") from None
    if cal.get("features") != list(FEATURES):
        raise UserError(f"{path}: calibration made for other features; rerun `mars-mbl bench accept`")
    return cal


def confidence(ev: dict, model: dict | None = None) -> float:
    """P(pose within WRONG_M of the truth | evidence) under the logistic `model` (default: shipped)."""
    model = model or calibration()["model"]
    z = float(np.dot(model["coef"], confidence_features(ev)) + model["intercept"])
    return 1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0)))


def variant_name(matcher: str, relight: bool, tilt: bool) -> str:
    """The name a localization's pose is calibrated under: sift, sift+relight, sift+relight+tilt, ..."""
    return matcher + (RELIGHT_SUFFIX if relight else "") + (TILT_SUFFIX if tilt else "")


def calibrated_name(variant: str) -> str:
    """The name a bench variant's poses are judged and calibrated under: the one `localize` gives the same
    run, which cannot tell a refined DTM from a product one (disk-lg+sfs+relight+tilt -> disk-lg+relight+tilt)."""
    return variant.replace(SFS_SUFFIX + RELIGHT_SUFFIX, RELIGHT_SUFFIX)


def threshold(level: str, matcher: str) -> float:
    """The confidence a pose of `matcher` (a bench name such as sift+relight, or a plain name) needs."""
    if level not in ACCEPT_LEVELS:
        raise UserError(f"--accept {level!r}: choose one of {', '.join(ACCEPT_LEVELS)}")
    levels = calibration()["levels"][level]
    return float(levels.get(matcher, levels["*"]))


def implausible(ev: dict, plausible: Plausibility = Plausibility()) -> str | None:
    """Why no confidence can make the pose acceptable (None when none of these tests refuses it)."""
    alt = ev.get("altitude_above_ground_m")
    lo, hi = plausible.altitude_m
    if alt is not None and not lo <= alt <= hi:
        return f"implausible pose: {alt:.1f} m above the ground (a flight is {lo:g}-{hi:g} m)"
    if ev["tilt_deg"] > plausible.max_tilt_deg:
        return f"implausible pose: tilted {ev['tilt_deg']:.1f} deg from nadir (at most {plausible.max_tilt_deg:g})"
    if ev["hull_share"] < plausible.min_hull_share:
        return (f"ill-conditioned pose: its inliers span {ev['hull_share']:.1%} of the query (at least "
                f"{plausible.min_hull_share:.0%})")
    free, off = ev.get("inliers_without_attitude"), ev.get("attitude_disagreement_deg")
    n = ev["num_inliers"]
    if (free is not None and off is not None and off > plausible.max_attitude_disagreement_deg
            and free >= plausible.attitude_inlier_ratio * n and free >= n + plausible.min_inliers_margin):
        return (f"attitude prior contradicted: without it the matches give {free} inliers (with it {n}) and a "
                f"camera {off:.1f} deg from its gravity; check --tilt-prior's order (pitch,roll), signs and axes")
    sigma = ev.get("position_sigma_m", 0.0)
    if not ev.get("attitude_prior") and (sigma is None or sigma > plausible.max_position_sigma_m):
        return ("uncertain pose: " + ("its covariance is degenerate" if sigma is None else
                f"its position's 1-sigma radius is {sigma:.2f} m") +
                f" (at most {plausible.max_position_sigma_m:g} m without the attitude; --tilt-prior removes the "
                "trade of tilt against position)")
    return None


def judge(ev: dict, matcher: str, level: str, center_world=None, prior_box_world=None,
          plausible: Plausibility = Plausibility()) -> str | None:
    """None when the pose is accepted at `level`, else the reason naming the test it failed
    (`center_world` is needed with a prior box)."""
    reason = implausible(ev, plausible)
    if reason:
        return reason
    if prior_box_world is not None:
        x0, y0, x1, y1 = prior_box_world
        x, y = float(center_world[0]), float(center_world[1])
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return f"pose ({x:.1f}, {y:.1f}) lies outside the prior's search box"
    need = threshold(level, matcher)
    if ev["confidence"] < need:
        return (f"low confidence {ev['confidence']:.2f} < {need:.2f} ({level}): {ev['num_inliers']} inliers "
                f"({ev['inlier_ratio']:.0%} of the matches) over {ev['hull_share']:.0%} of the query, "
                f"runner-up {ev['runner_up_inliers']}")
    return None


def hull_share(uv: np.ndarray, width: int, height: int) -> float:
    """Area of the convex hull of image points as a share of the image."""
    if len(uv) < 3:
        return 0.0
    hull = cv2.convexHull(np.asarray(uv, np.float32).reshape(-1, 1, 2))
    return float(cv2.contourArea(hull)) / float(width * height)


def runner_up_inliers(pts_world: np.ndarray, uv: np.ndarray, inliers: np.ndarray, camera: PinholeCamera,
                      reproj_px: float, iterations: int = 300, gravity_cam: np.ndarray | None = None,
                      level_seed_px: float = 0.0) -> int:
    """Inliers of the best pose among the matches the first pose did not explain (0 when too few), by
    the same solver: with the gravity direction when the first pose had it, else cv2's RANSAC and, with
    `level_seed_px`, the level-seeded one (`mbl.localize.pose.free_pose`), the larger count."""
    rest = ~inliers
    if rest.sum() < 6:
        return 0
    obj = pts_world[rest] - pts_world[rest].mean(axis=0)
    uv_rest = uv[rest].astype(np.float64)
    if gravity_cam is not None:
        return best_gravity_pose(obj, uv_rest, camera.K, gravity_cam, iterations, reproj_px)[0]
    seeded = 0
    if level_seed_px > 0:
        res = solve_pnp_level_seed(obj, uv_rest, camera, level_seed_px, iterations, reproj_px, min_inliers=6)
        seeded = int(np.count_nonzero(res.inliers)) if res.inliers is not None else 0
    try:
        found, _, _, idx = cv2.solvePnPRansac(obj, uv_rest, camera.K, None,
                                              iterationsCount=iterations, reprojectionError=reproj_px,
                                              confidence=0.99, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return seeded
    return max(seeded, int(len(idx)) if found and idx is not None else 0)


def _residuals(params: np.ndarray, obj: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Reprojection residuals (2N) of pose params (rvec of R_cam_from_world, centre in the local frame)."""
    R, _ = cv2.Rodrigues(params[:3])
    cam = (obj - params[3:]) @ R.T
    proj = cam[:, :2] / cam[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    return (proj - uv).ravel()


def position_covariance(R_world_from_cam: np.ndarray, center_world: np.ndarray, pts_world: np.ndarray,
                        uv: np.ndarray, camera: PinholeCamera, tilt_sigma_deg: float | None = None,
                        dtm_sigma_m: float | None = None) -> np.ndarray | None:
    """3x3 covariance (m^2) of the camera centre from the inliers' reprojection errors, and with
    `tilt_sigma_deg` the attitude prior PnP was given (gravity known to that accuracy: what resolves a
    nadir view's trade of tilt against position), and with `dtm_sigma_m` the DTM's own error (`_dtm_term`).
    None when the problem is degenerate: fewer than 4 points or a singular normal matrix."""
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
    info = J.T @ J / max(sigma2, 1e-12)
    if tilt_sigma_deg is not None:
        info += _gravity_information(p0[:3], math.radians(tilt_sigma_deg))
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None
    if dtm_sigma_m:
        cov = cov + _dtm_term(cov, J / max(sigma2, 1e-12), p0, obj, uv, camera.K, r0, dtm_sigma_m)
    return cov[3:, 3:]


def _dtm_term(cov: np.ndarray, JW: np.ndarray, p0: np.ndarray, obj: np.ndarray, uv: np.ndarray, K: np.ndarray,
              r0: np.ndarray, sigma_m: float) -> np.ndarray:
    """6x6 pose covariance a DTM error of `sigma_m` (1 sigma) adds. Every inlier's world point takes its
    height from the DTM, and what moves a pose is the error's low orders over the footprint: an offset
    (the camera rises with the ground) and a tilt either way (the camera tilts with it, and at altitude
    that moves it sideways), each of `sigma_m` at the inliers' RMS radius. Each mode's height change is
    carried through one Gauss-Newton step of the pose; noise at smaller scales averages out over the
    inliers or is rejected by RANSAC. The reprojection residuals cannot show these errors: a tilted
    ground and a tilted camera fit the matches equally well."""
    xy = obj[:, :2] - obj[:, :2].mean(axis=0)
    radius = max(float(np.sqrt((xy**2).sum(axis=1).mean())), 1e-6)
    out = np.zeros((6, 6))
    for mode in (np.ones(len(obj)), xy[:, 0] / radius, xy[:, 1] / radius):
        moved = obj.copy()
        moved[:, 2] += sigma_m * mode
        dp = -cov @ (JW.T @ (_residuals(p0, moved, uv, K) - r0))
        out += np.outer(dp, dp)
    return out


def _gravity_information(rvec: np.ndarray, sigma_rad: float) -> np.ndarray:
    """6x6 information of a gravity direction known to `sigma_rad` in the camera frame: the two components
    of the camera's down vector across itself, as functions of the rotation (the centre is free)."""
    def down(r):
        R, _ = cv2.Rodrigues(r)
        return R @ np.array([0.0, 0.0, -1.0])

    g = down(rvec)
    a = np.cross(g, [1.0, 0.0, 0.0] if abs(g[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    axes = np.stack([a, np.cross(g, a)])
    Jp = np.zeros((2, 6))
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-6
        Jp[:, k] = axes @ (down(rvec + d) - down(rvec - d)) / 2e-6
    return Jp.T @ Jp / sigma_rad**2


def attitude_check(free_pnp, gravity_cam: np.ndarray) -> dict:
    """What the matches say of an attitude prior: the inliers of the pose solved without it and the angle
    between that pose's gravity (in the camera) and the prior's (None without such a pose)."""
    if free_pnp is None or not free_pnp.ok:
        return {"inliers_without_attitude": 0 if free_pnp is None or free_pnp.inliers is None
                else int(np.count_nonzero(free_pnp.inliers)), "attitude_disagreement_deg": None}
    down_cam = np.asarray(free_pnp.R_world_from_cam, float).T @ np.array([0.0, 0.0, -1.0])
    g = np.asarray(gravity_cam, float) / np.linalg.norm(gravity_cam)
    off = float(np.degrees(np.arccos(np.clip(down_cam @ g, -1.0, 1.0))))
    return {"inliers_without_attitude": int(np.count_nonzero(free_pnp.inliers)),
            "attitude_disagreement_deg": round(off, 3)}


def pose_evidence(pnp, pts_world: np.ndarray, uv: np.ndarray, owner: np.ndarray, camera: PinholeCamera,
                  reproj_px: float, ground_z: float | None, gravity_cam: np.ndarray | None = None,
                  position_sigma_m: float | None = None, level_seed_px: float = 0.0) -> dict:
    """The evidence of the module docstring for a solved pose (`pnp.ok` or a refused one with a pose);
    `gravity_cam`: the IMU's gravity direction the pose was solved with, if any; `position_sigma_m`:
    `position_sigma` of its covariance (None: degenerate); `level_seed_px`: the free solver's seed
    threshold, so the runner-up is sought as the pose was."""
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
        "runner_up_inliers": runner_up_inliers(pts_world, uv, inl, camera, reproj_px, gravity_cam=gravity_cam,
                                               level_seed_px=level_seed_px),
        "tilt_deg": round(tilt, 3),
        "altitude_above_ground_m": None if ground_z is None else round(float(pnp.center_world[2] - ground_z), 3),
        "attitude_prior": gravity_cam is not None,
        "position_sigma_m": position_sigma_m,
    }
    ev["confidence"] = round(confidence(ev), 4)
    return ev
