"""The pose: the most confident matches of all windows through RANSAC-PnP, the evidence for and against
the pose, and the acceptance test's verdict on it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from martian_cli.errors import UserError
from martian_cli.frames import Grid, PinholeCamera

from ..acceptance import attitude_check, judge, pose_evidence, position_covariance, position_sigma, threshold
from ..geometry import Elevation, PnPResult, solve_pnp
from ..gravity_pnp import solve_pnp_gravity, solve_pnp_level_seed
from .config import LocalizeConfig
from .windows import WindowMatches


@dataclass
class PoseSolution:
    """RANSAC-PnP on the matches of `found` that passed the confidence threshold."""

    found: list[WindowMatches]
    keep: np.ndarray  # over every match of `found`, in order: above the threshold
    owner_all: np.ndarray  # over every match of `found`: the index of its window in `found`
    threshold: float
    pts: np.ndarray  # the kept matches' world points (N, 3)
    uv: np.ndarray  # the kept matches' original query pixels (N, 2)
    pnp: PnPResult
    inliers: np.ndarray  # over the kept matches
    gravity_cam: np.ndarray | None = None  # the IMU's gravity direction PnP was given, if any
    free_pnp: PnPResult | None = None  # with an attitude prior: the same matches solved without it

    @property
    def owner(self) -> np.ndarray:
        """The window index of each kept match."""
        return self.owner_all[self.keep]


def select_confident(conf: np.ndarray, start: float, step: float, min_count: int) -> tuple[np.ndarray, float]:
    """Mask of conf >= t for the highest t in start, start - step, ... (down to 0) keeping >= min_count."""
    t = start
    while t > 1e-9 and np.count_nonzero(conf >= t) < min_count:
        t -= step
    t = max(t, 0.0)
    return conf >= t, round(t, 6)


def solve_pose(found: list[WindowMatches], cam: PinholeCamera, cfg: LocalizeConfig,
               gravity_cam: np.ndarray | None = None) -> PoseSolution:
    """One global confidence threshold over all windows' matches, then RANSAC-PnP on those above it (with
    the camera's gravity direction when the IMU gives it: `mbl.gravity_pnp`)."""
    conf = np.concatenate([f.matches.conf for f in found])
    keep, threshold = select_confident(conf, cfg.conf_threshold, cfg.conf_step, cfg.min_matches)
    pts = np.concatenate([f.pts_world for f in found])[keep]
    uv = np.concatenate([f.uv_query for f in found])[keep]
    owner_all = np.concatenate([np.full(len(f.matches), i) for i, f in enumerate(found)])
    free = None
    if gravity_cam is None:
        pnp = free_pose(pts, uv, cam, cfg)
    else:
        pnp = solve_pnp_gravity(pts, uv, cam, gravity_cam, cfg.tilt_prior_sigma_deg, cfg.ransac_iterations,
                                cfg.ransac_reproj_px, cfg.min_inliers)
        # the prior is checked against the image: a wrong one (axes swapped, a sign flipped) still gives
        # a pose, from the few matches it can explain (acceptance.attitude_check)
        free = free_pose(pts, uv, cam, cfg)
    inliers = pnp.inliers if pnp.inliers is not None else np.zeros(len(uv), bool)
    return PoseSolution(found, keep, owner_all, threshold, pts, uv, pnp, inliers, gravity_cam, free)


def free_pose(pts: np.ndarray, uv: np.ndarray, cam: PinholeCamera, cfg: LocalizeConfig) -> PnPResult:
    """Six-DoF PnP with no attitude prior: cv2's RANSAC and, unless `cfg.level_seed_px` is 0, the
    level-seeded one (`gravity_pnp.solve_pnp_level_seed`); of the two, a plausible pose before an
    implausible one, then the one with more inliers."""
    pnp = solve_pnp(pts, uv, cam, cfg.ransac_iterations, cfg.ransac_reproj_px, cfg.ransac_confidence, cfg.min_inliers)
    if cfg.level_seed_px <= 0:
        return pnp
    seeded = solve_pnp_level_seed(pts, uv, cam, cfg.level_seed_px, cfg.ransac_iterations, cfg.ransac_reproj_px,
                                  cfg.min_inliers)
    return max((pnp, seeded), key=lambda p: (p.ok, p.R_world_from_cam is not None, _count(p.inliers)))


def _count(inliers: np.ndarray | None) -> int:
    return 0 if inliers is None else int(np.count_nonzero(inliers))


def pose_fields(sol: PoseSolution, counts: dict, cam: PinholeCamera, cfg: LocalizeConfig, grid: Grid,
                elevation: Elevation) -> dict:
    """What the result says of the matches, the windows they came from and, when RANSAC-PnP found a pose
    (accepted or not), what speaks for and against it."""
    owner = sol.owner
    used = []
    for i, f in enumerate(sol.found):
        n_keep = int(np.count_nonzero(owner == i))
        if n_keep:
            used.append({**f.window.to_dict(), "num_matches": n_keep,
                         "num_inliers": int(np.count_nonzero(sol.inliers & (owner == i)))})
    fields = {"num_matches": len(sol.uv), "num_inliers": int(sol.inliers.sum()),
              "num_candidates": sum(len(f.matches) for f in sol.found), "conf_threshold_used": sol.threshold,
              "windows": counts, "windows_used": used}
    pnp = sol.pnp
    if pnp.R_world_from_cam is not None:
        cov = position_covariance(pnp.R_world_from_cam, pnp.center_world, sol.pts[sol.inliers], sol.uv[sol.inliers],
                                  cam, None if sol.gravity_cam is None else cfg.tilt_prior_sigma_deg, cfg.dtm_sigma_m)
        fields["evidence"] = pose_evidence(pnp, sol.pts, sol.uv, owner, cam, cfg.ransac_reproj_px,
                                           ground_z(grid, elevation, pnp.center_world), sol.gravity_cam,
                                           position_sigma(cov), cfg.level_seed_px)
        if sol.gravity_cam is not None:
            fields["evidence"].update(attitude_check(sol.free_pnp, sol.gravity_cam))
        fields["position_covariance_m2"] = None if cov is None else [[float(f"{v:.6g}") for v in r] for r in cov]
    return fields


def verdict(sol: PoseSolution, evidence: dict | None, matcher_label: str, cfg: LocalizeConfig, prior_box,
            grid: Grid, disagreement: str | None = None) -> tuple[str | None, dict]:
    """Why no pose is given (None: one is) and the fields that carry the pose. A pose the acceptance test
    refuses stays in the result apart from an accepted one, for a user who wants to look. `disagreement`:
    why the second look contradicts the pose (`view.disagreement`), a refusal of its own."""
    pnp = sol.pnp
    if not pnp.ok:
        return pnp.reason, {}
    R = [[float(v) for v in row] for row in pnp.R_world_from_cam]
    C = [float(v) for v in pnp.center_world]
    refused = judge(evidence, matcher_label, cfg.accept, pnp.center_world, prior_box, cfg.plausibility) or disagreement
    # which calibrated threshold the confidence met (or missed), for a user who wants another level
    accept = {"calibrated_as": matcher_label, "level": cfg.accept,
              "threshold": round(threshold(cfg.accept, matcher_label), 4)}
    if refused:
        return refused, {"candidate_center_world": C, "candidate_R_world_from_cam": R, "acceptance": accept}
    lat, lon = grid.crs.to_latlon(pnp.center_world[0], pnp.center_world[1])
    return None, {"center_world": C, "R_world_from_cam": R, "lat": float(lat), "lon": float(lon),
                  "reprojection_rms_px": round(pnp.rms_px, 4), "acceptance": accept}


def ground_z(grid: Grid, elevation: Elevation, center_world) -> float | None:
    """The elevation under a camera centre, where the elevation the localizer read covers it."""
    col, row = grid.world_to_pixel(float(center_world[0]), float(center_world[1]))
    col, row = int(round(float(col))), int(round(float(row)))
    if not (0 <= col < grid.width and 0 <= row < grid.height):
        return None
    try:
        z = float(elevation.window(grid.window(col, row, 1, 1))[0, 0])
    except (UserError, IndexError, ValueError):
        return None
    return z if np.isfinite(z) else None
