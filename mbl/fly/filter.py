"""The navigation filter: VIO increments predict the horizontal position, map-based fixes correct it.

VIO's error is mostly a bias (its scale and heading, `vio.py`), so the filter estimates it: a Kalman
filter on (x, y, a, c), where a true increment is VIO's increment v corrected by a small similarity,

    dp = v + a v + c perp(v),    perp(v) = (-v_y, v_x),

a the scale correction (about -s) and c the heading correction (about b, radians). Between two fixes the
position error grows with the distance flown times the bias error, and each fix measures that growth, so
after a fix or two the filter flies on corrected odometry and its error between fixes shrinks from
drift x distance to what the heading random walk and the noise add. The process noise is VIO's own
model (`VioConfig`): white position noise and the heading random walk. A fix is gated on its Mahalanobis
distance to the prediction before it is fused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vio import VioConfig


@dataclass(frozen=True)
class FilterConfig:
    gate_chi2: float = 13.82  # d^2 above this rejects a fix: the chi-square 99.9 % point with 2 dof (ours)
    fix_sigma_floor_m: float = 0.5  # per axis, added in quadrature to a fix's covariance (ours): the PnP
    # covariance says what the pixels say, a lower bound when the DTM (1 m posts) or the matches are biased
    start_sigma_m: float = 0.5  # the take-off position, known (surveyed airfield; ours)


@dataclass(frozen=True)
class Innovation:
    nu: np.ndarray  # fix minus prediction, metres
    S: np.ndarray  # its covariance, m^2
    d2: float  # Mahalanobis distance squared


H = np.hstack([np.eye(2), np.zeros((2, 2))])  # a fix measures the position


class PositionFilter:
    def __init__(self, xy0, cfg: FilterConfig, vio: VioConfig):
        self.cfg = cfg
        self.vio = vio
        self.state = np.array([*np.asarray(xy0, float)[:2], 0.0, 0.0])
        # the bias prior: |s| and |b0| are at most the drift (vio.py), and the walk has not moved yet
        self.cov = np.diag([cfg.start_sigma_m ** 2] * 2 + [max(vio.drift, 1e-6) ** 2] * 2)

    @property
    def x(self) -> np.ndarray:
        """The position estimate (x, y), metres."""
        return self.state[:2]

    @property
    def P(self) -> np.ndarray:
        """Its covariance, m^2."""
        return self.cov[:2, :2]

    @property
    def heading_bias_rad(self) -> float:
        """How far VIO's heading runs clockwise of the truth, as estimated (c)."""
        return float(self.state[3])

    def predict(self, increment, distance_m: float) -> None:
        v = np.asarray(increment, float)
        M = np.array([[v[0], -v[1]], [v[1], v[0]]])  # d(dp)/d(a, c)
        F = np.eye(4)
        F[:2, 2:] = M
        self.state = np.concatenate([self.state[:2] + v + M @ self.state[2:], self.state[2:]])
        dd = float(distance_m)
        q = np.array([self.vio.noise_m_per_sqrt_m ** 2 * dd] * 2 + [0.0, self.vio.walk_rad_per_sqrt_m ** 2 * dd])
        self.cov = F @ self.cov @ F.T + np.diag(q)

    def fix_covariance(self, position_covariance_m2) -> np.ndarray:
        """A fix's horizontal covariance: localize's PnP covariance (x, y block) plus the floor."""
        cov = np.asarray(position_covariance_m2, float)[:2, :2]
        return 0.5 * (cov + cov.T) + np.eye(2) * self.cfg.fix_sigma_floor_m ** 2

    def innovation(self, z, R) -> Innovation:
        nu = np.asarray(z, float)[:2] - self.x
        S = self.P + R
        return Innovation(nu, S, float(nu @ np.linalg.solve(S, nu)))

    def update(self, z, R) -> Innovation:
        """Fuse a fix that passed the gate (check `innovation(z, R).d2 <= cfg.gate_chi2` first)."""
        inn = self.innovation(z, R)
        K = self.cov @ H.T @ np.linalg.inv(inn.S)
        self.state = self.state + K @ inn.nu
        I_KH = np.eye(4) - K @ H
        self.cov = I_KH @ self.cov @ I_KH.T + K @ R @ K.T  # Joseph form: stays symmetric positive
        return inn
