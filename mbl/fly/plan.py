"""The flight plan (waypoints given in JSON, or a generated traverse) and the true trajectory along it.

Waypoints are in the map's CRS metres with an altitude above ground; the helicopter flies straight legs
between them at a constant ground speed, its altitude above ground interpolated along each leg (terrain
following, as Ingenuity holds height with its laser altimeter). Take-off and landing are not flown: the
flight starts at the first waypoint at its altitude, at a known position. The true trajectory is the plan
sampled every `step_m` (and at every fix), with small attitude perturbations.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import read_user_json

ALTITUDE_ACCEPTED_M = (10.0, 500.0)  # refused outside this
ALTITUDE_DOCUMENTED_M = (64.0, 200.0)  # the MARTIAN observations' range, what localize is tested at


@dataclass(frozen=True)
class Waypoint:
    x: float  # map CRS metres (easting)
    y: float  # map CRS metres (northing)
    altitude_m: float  # above the ground below it

    def to_dict(self) -> dict:
        return {"x": self.x, "y": self.y, "altitude_m": self.altitude_m}


@dataclass(frozen=True)
class Trajectory:
    """The true flight, one row per sample: time, distance flown, position, altitude, attitude."""

    t_s: np.ndarray
    distance_m: np.ndarray
    xy: np.ndarray  # (N, 2) map CRS metres
    altitude_m: np.ndarray  # above ground
    z_m: np.ndarray  # elevation of the camera: the ground below plus the altitude
    yaw_deg: np.ndarray  # heading of the image top: the direction of travel, perturbed (compass)
    pitch_deg: np.ndarray
    roll_deg: np.ndarray


def check_altitude(altitude_m: float, what: str = "--altitude") -> float:
    lo, hi = ALTITUDE_ACCEPTED_M
    if not (math.isfinite(altitude_m) and lo <= altitude_m <= hi):
        raise UserError(f"{what} {altitude_m} m: altitudes above ground must be {lo:g}-{hi:g} m "
                        f"({ALTITUDE_DOCUMENTED_M[0]:g}-{ALTITUDE_DOCUMENTED_M[1]:g} m is the tested range)")
    return float(altitude_m)


def read_plan(path: str | os.PathLike) -> list[Waypoint]:
    """A plan JSON: {"waypoints": [{"x": m, "y": m, "altitude_m": m}, ...]} (or [[x, y, alt], ...])."""
    path = Path(path)
    doc = read_user_json(path, "--plan waypoints JSON")
    items = doc.get("waypoints") if isinstance(doc, dict) else doc
    if not isinstance(items, list) or len(items) < 2:
        raise UserError(f"--plan {path}: expected {{\"waypoints\": [...]}} with at least 2 waypoints")
    wps = []
    for i, w in enumerate(items):
        try:
            x, y, alt = (float(w[k]) for k in ("x", "y", "altitude_m")) if isinstance(w, dict) else map(float, w)
        except (KeyError, TypeError, ValueError):
            raise UserError(f"--plan {path}: waypoint {i} must be {{\"x\", \"y\", \"altitude_m\"}} in metres") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise UserError(f"--plan {path}: waypoint {i} has a non-finite position")
        wps.append(Waypoint(x, y, check_altitude(alt, f"--plan waypoint {i} altitude")))
    if path_length(wps) <= 0:
        raise UserError(f"--plan {path}: the waypoints do not move (zero length)")
    return wps


def path_length(wps: list[Waypoint]) -> float:
    return float(sum(math.hypot(b.x - a.x, b.y - a.y) for a, b in zip(wps, wps[1:], strict=False)))


def generate_plan(inner, length_m: float, altitude_m: float, rng: np.random.Generator, has_terrain,
                  leg_m: float = 250.0, turn_deg: float = 30.0) -> list[Waypoint]:
    """A traverse of `length_m` inside `inner` (xmin, ymin, xmax, ymax): from a corner towards the
    centre, legs of up to `leg_m` turning by up to `turn_deg` (wider when a wall is near), every leg
    over terrain (`has_terrain(x, y)` on arrays). Mostly outbound, like Ingenuity's traverses, so VIO
    drift does not cancel on the way back."""
    xmin, ymin, xmax, ymax = inner
    side = min(xmax - xmin, ymax - ymin)
    if side < 20.0:
        raise UserError(f"the site leaves no room for a flight at {altitude_m:g} m: the camera footprint must stay on "
                        "the map and the site; lower --altitude or use a larger site")
    leg_m = min(leg_m, 0.8 * side)
    corners = [(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)]
    p = np.array(corners[int(rng.integers(4))], float)
    centre = np.array([0.5 * (xmin + xmax), 0.5 * (ymin + ymax)])
    heading = math.degrees(math.atan2(*(centre - p)))  # compass: atan2(east, north)
    points = [p]
    left = float(length_m)
    while left > 1e-6:
        leg = min(leg_m, left)
        for attempt in range(400):
            turn = turn_deg if attempt < 100 else 180.0  # a wall ahead: any direction
            h = heading + rng.uniform(-turn, turn)
            q = p + leg * np.array([math.sin(math.radians(h)), math.cos(math.radians(h))])
            s = np.linspace(0.0, 1.0, max(2, int(leg // 5) + 1))[:, None]
            pts = p + s * (q - p)
            if (xmin <= q[0] <= xmax and ymin <= q[1] <= ymax) and np.all(has_terrain(pts[:, 0], pts[:, 1])):
                break
        else:
            raise UserError("could not plan a traverse over terrain inside the site; give --plan waypoints")
        points.append(q)
        p, heading, left = q, h, left - leg
    return [Waypoint(float(x), float(y), float(altitude_m)) for x, y in points]


def sample_trajectory(wps: list[Waypoint], step_m: float, fix_every_m: float, speed_m_s: float,
                      attitude_sigma_deg: float, rng: np.random.Generator, ground) -> tuple[Trajectory, np.ndarray]:
    """The plan sampled every `step_m` and at every multiple of `fix_every_m`; returns the trajectory and
    the indices of its fix samples. `ground(x, y)`: the true surface's elevation. Attitude: yaw along the
    leg plus N(0, sigma) per sample, pitch and roll N(0, sigma) (gusts and manoeuvres; sigma is ours)."""
    xy = np.array([[w.x, w.y] for w in wps])
    alt = np.array([w.altitude_m for w in wps])
    moves = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 0])  # a repeated waypoint is no leg
    xy, alt = xy[moves], alt[moves]
    seg = np.hypot(*np.diff(xy, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    # a relative tolerance: a generated 150 m route sums to 149.99999999999 m and keeps its fix at 150
    fixes = np.arange(1, int(math.floor(total / fix_every_m * (1 + 1e-9))) + 1) * fix_every_m
    d = np.unique(np.round(np.concatenate([np.arange(0.0, total, step_m), fixes, [total]]), 6))
    k = np.clip(np.searchsorted(cum, d, side="right") - 1, 0, len(seg) - 1)
    u = ((d - cum[k]) / seg[k])[:, None]
    pos = xy[k] + u * (xy[k + 1] - xy[k])
    heading = np.degrees(np.arctan2(*(xy[k + 1] - xy[k]).T)) % 360.0
    n = len(d)
    jitter = rng.normal(0.0, attitude_sigma_deg, (n, 3))
    agl = alt[k] + u[:, 0] * (alt[k + 1] - alt[k])
    traj = Trajectory(d / speed_m_s, d, pos, agl, ground(pos[:, 0], pos[:, 1]) + agl,
                      (heading + jitter[:, 0]) % 360.0, jitter[:, 1], jitter[:, 2])
    return traj, np.searchsorted(d, np.round(fixes, 6))
