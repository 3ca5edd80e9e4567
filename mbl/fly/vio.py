"""Visual-inertial odometry as an error model: the true motion, integrated with the errors VIO makes.

Each increment of true horizontal motion dp (over dd metres flown) is seen by VIO as

    v = (1 + s) R(b) dp + n,    n ~ N(0, sigma_n^2 dd) per axis,

with s the scale error (one per flight), b the heading error (R turns clockwise by b: VIO believes it
flies b further clockwise than it does), starting at b0 and drifting as a random walk, and n white noise.
A downward camera without absolute references observes neither its scale (through the altimeter's and
the ground plane's errors) nor its heading (the gyro's bias integrates), which is why MAVeN, Ingenuity's
VIO, drifts in position and heading over long flights (Bayard et al. 2019, "Vision-Based Navigation for
the NASA Mars Helicopter", AIAA SciTech 2019-1411: the filter has no absolute reference and resets its
base frame; a known long-term drift in position and heading).

`drift` is the error per distance flown: s = drift cos(theta) and b0 = drift sin(theta) rad for a direction
theta drawn per flight, so a straight flight of D metres ends drift * D off from these two alone, whatever
the seed. The 2 % default is the issue's figure (a few percent of distance is the usual VIO drift). The
split, the random walk's size (its own error at 1 km: `walk_share` of drift * 1 km) and the noise are our
choices, not measured figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from martian_cli.errors import UserError

WALK_REFERENCE_M = 1000.0


@dataclass(frozen=True)
class VioConfig:
    drift: float = 0.02  # horizontal error per distance flown (fraction), from scale and heading bias
    walk_share: float = 0.25  # heading random walk: its position error after 1 km, in drift * 1 km (ours)
    noise_m_per_sqrt_m: float = 0.02  # white position noise, metres per sqrt(metre flown) (ours)

    def check(self) -> None:
        if not (math.isfinite(self.drift) and self.drift >= 0.0):
            raise UserError(f"--vio-drift {self.drift}: the drift is a fraction of the distance flown, 0 or more "
                            "(0.02 = 2 %)")
        if self.drift > 0.5:
            raise UserError(f"--vio-drift {self.drift}: above 0.5 (50 % of the distance) is not odometry")

    @property
    def walk_rad_per_sqrt_m(self) -> float:
        # a heading random walk w adds sqrt(w^2 D^3 / 3) of cross-track error after D metres
        return self.walk_share * self.drift * math.sqrt(3.0 / WALK_REFERENCE_M)


@dataclass(frozen=True)
class VioTrack:
    increments: np.ndarray  # (N-1, 2) what VIO reports between samples, metres
    xy: np.ndarray  # (N, 2) the VIO-only estimate, from the known start
    heading_error_deg: np.ndarray  # (N,) VIO's heading error (its yaw minus the true yaw)
    scale_error: float


def integrate(xy_true: np.ndarray, distance_m: np.ndarray, cfg: VioConfig, rng: np.random.Generator) -> VioTrack:
    """VIO over a true trajectory (samples of position and distance flown), seeded by `rng`."""
    dd = np.diff(distance_m)
    dp = np.diff(xy_true, axis=0)
    theta = rng.uniform(0.0, 2.0 * math.pi)
    scale, b0 = cfg.drift * math.cos(theta), cfg.drift * math.sin(theta)
    walk = rng.normal(0.0, 1.0, len(dd)) * cfg.walk_rad_per_sqrt_m * np.sqrt(dd)
    b = b0 + np.concatenate([[0.0], np.cumsum(walk)])  # heading error at each sample
    c, s = np.cos(b[:-1]), np.sin(b[:-1])
    turned = np.stack([c * dp[:, 0] + s * dp[:, 1], -s * dp[:, 0] + c * dp[:, 1]], 1)  # clockwise by b
    noise = rng.normal(0.0, 1.0, dp.shape) * cfg.noise_m_per_sqrt_m * np.sqrt(dd)[:, None]
    inc = (1.0 + scale) * turned + noise
    xy = xy_true[0] + np.concatenate([np.zeros((1, 2)), np.cumsum(inc, axis=0)])
    return VioTrack(inc, xy, np.degrees(b), scale)
