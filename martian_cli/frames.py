"""Frames and conventions: the one place that defines them.

World W: the site's projected map coordinates in metres (x east, y north, z up), an equirectangular
projection on a Mars sphere (see `MarsCRS`). Camera: OpenCV (x right, y down, z forward). Poses are
`R_world_from_cam` (3x3) and `center_world` (3,). Sun: elevation above the horizon and azimuth
clockwise from north (compass), degrees. Pixel (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from .errors import UserError

MARS_RADIUS_M = 3396190.0  # IAU Mars sphere used by USGS/HiRISE mosaics


@dataclass(frozen=True)
class MarsCRS:
    """Equirectangular projection on a Mars sphere.

    x = R cos(lat_ts) (lon - lon0), y = R lat (radians, planetocentric, east-positive longitude),
    the layout of HiRISE DTM/ortho products and of the USGS Mars 2020 mosaics.
    """

    radius_m: float = MARS_RADIUS_M
    lat_ts_deg: float = 0.0  # latitude of true scale (standard parallel)
    lon0_deg: float = 0.0  # central meridian, east-positive

    def to_latlon(self, x, y):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        lat = np.degrees(y / self.radius_m)
        lon = self.lon0_deg + np.degrees(x / (self.radius_m * math.cos(math.radians(self.lat_ts_deg))))
        return lat, lon

    def from_latlon(self, lat, lon):
        lat = np.asarray(lat, dtype=np.float64)
        lon = np.asarray(lon, dtype=np.float64)
        x = self.radius_m * math.cos(math.radians(self.lat_ts_deg)) * np.radians(lon - self.lon0_deg)
        y = self.radius_m * np.radians(lat)
        return x, y

    def same_as(self, other: "MarsCRS", tol: float = 1e-6) -> bool:
        return (
            abs(self.radius_m - other.radius_m) <= tol * self.radius_m
            and abs(self.lat_ts_deg - other.lat_ts_deg) <= tol
            and abs(self.lon0_deg - other.lon0_deg) <= tol
        )

    def to_dict(self) -> dict:
        return {"projection": "equirectangular", "radius_m": self.radius_m,
                "lat_ts_deg": self.lat_ts_deg, "lon0_deg": self.lon0_deg}

    @classmethod
    def from_dict(cls, d: dict) -> "MarsCRS":
        return cls(float(d["radius_m"]), float(d["lat_ts_deg"]), float(d["lon0_deg"]))


@dataclass(frozen=True)
class Grid:
    """A north-up raster grid: square pixels of `res` metres, top-left corner at (x0, y0)."""

    x0: float  # world x of the left edge of column 0
    y0: float  # world y of the top edge of row 0
    res: float  # metres per pixel
    width: int
    height: int
    crs: MarsCRS = MarsCRS()

    def pixel_to_world(self, col, row):
        """Pixel-centre coordinates (col, row may be fractional) to world x, y."""
        return self.x0 + (np.asarray(col) + 0.5) * self.res, self.y0 - (np.asarray(row) + 0.5) * self.res

    def world_to_pixel(self, x, y):
        return (np.asarray(x) - self.x0) / self.res - 0.5, (self.y0 - np.asarray(y)) / self.res - 0.5

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the pixel edges."""
        return (self.x0, self.y0 - self.height * self.res, self.x0 + self.width * self.res, self.y0)

    @property
    def center(self) -> tuple[float, float]:
        xmin, ymin, xmax, ymax = self.bounds
        return (0.5 * (xmin + xmax), 0.5 * (ymin + ymax))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def window(self, col0: int, row0: int, width: int, height: int) -> "Grid":
        return Grid(self.x0 + col0 * self.res, self.y0 - row0 * self.res, self.res, width, height, self.crs)

    def covering(self, bounds, res: float) -> "Grid":
        """A grid of pixel size `res` on the same CRS covering `bounds` (xmin, ymin, xmax, ymax)."""
        xmin, ymin, xmax, ymax = bounds
        w = max(1, int(round((xmax - xmin) / res)))
        h = max(1, int(round((ymax - ymin) / res)))
        return Grid(xmin, ymax, res, w, h, self.crs)

    def to_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "res": self.res, "width": self.width,
                "height": self.height, "crs": self.crs.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        return cls(float(d["x0"]), float(d["y0"]), float(d["res"]), int(d["width"]), int(d["height"]),
                   MarsCRS.from_dict(d["crs"]))


# ---------------------------------------------------------------------------------------- sun

def sun_direction(el_deg: float, az_deg: float) -> np.ndarray:
    """Unit vector towards the sun in W (x east, y north, z up); azimuth clockwise from north."""
    el, az = math.radians(el_deg), math.radians(az_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def sun_angle_deg(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Angle between the directions of two suns (elevation, compass azimuth), degrees."""
    return math.degrees(math.acos(float(np.clip(np.dot(sun_direction(*a), sun_direction(*b)), -1.0, 1.0))))


def paper_to_compass_az(az_paper_deg: float) -> float:
    """The paper's renderer measures azimuth counterclockwise from east: compass = 90 - paper."""
    return (90.0 - az_paper_deg) % 360.0


compass_to_paper_az = paper_to_compass_az  # the map is its own inverse


class AzConvention(str, Enum):
    """How a user's azimuth is measured: `compass`, clockwise from north (what mars-mbl uses and writes
    everywhere), or `martian`, the paper's renderer, counterclockwise from east (compass = 90 - martian)."""

    compass = "compass"
    martian = "martian"

    @classmethod
    def parse(cls, name: str | AzConvention) -> AzConvention:
        try:
            return cls(name)
        except ValueError:
            raise UserError(f"unknown azimuth convention {name!r}; use compass or martian") from None

    def to_compass(self, az_deg: float) -> float:
        """An azimuth given in this convention, as compass degrees in [0, 360)."""
        return paper_to_compass_az(az_deg) if self is AzConvention.martian else az_deg % 360.0

    def from_compass(self, az_deg: float) -> float:
        """A compass azimuth in this convention (compass ones as they are)."""
        return compass_to_paper_az(az_deg) if self is AzConvention.martian else az_deg


# ------------------------------------------------------------------------------------ cameras

BLENDER_FROM_OPENCV_CAM = np.diag([1.0, -1.0, -1.0])  # Blender cam looks along -Z with +Y up


def opencv_pose_from_blender(matrix_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blender camera matrix_world (4x4) -> (R_world_from_cam, center_world) in OpenCV convention."""
    m = np.asarray(matrix_world, dtype=np.float64)
    return m[:3, :3] @ BLENDER_FROM_OPENCV_CAM, m[:3, 3].copy()


def blender_matrix_from_opencv(R_world_from_cam: np.ndarray, center_world: np.ndarray) -> np.ndarray:
    """Inverse of `opencv_pose_from_blender`."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(R_world_from_cam) @ BLENDER_FROM_OPENCV_CAM
    m[:3, 3] = center_world
    return m


def rotation_from_ypr(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """R_world_from_cam for a camera with heading `yaw` (clockwise from north, of the image top),
    `pitch` (tilt of the optical axis away from nadir towards the image top) and `roll` about the axis.

    yaw = pitch = roll = 0 is a nadir camera, north-up and east-right in the image.
    """
    nadir = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # x->E, y(down)->S, z->down
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    # yaw: rotate about world up, clockwise seen from above (compass)
    Rz = np.array([[math.cos(y), math.sin(y), 0.0], [-math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    # pitch about camera x, roll about camera z (both in the camera frame)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(p), -math.sin(p)], [0.0, math.sin(p), math.cos(p)]])
    Rc = np.array([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return Rz @ nadir @ Rx @ Rc


def gravity_in_camera(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """World down (0, 0, -1) in the camera frame of `rotation_from_ypr(any yaw, pitch, roll)`: what an IMU's
    attitude gives a camera on a vehicle (the yaw does not enter). (0, 0, 1), the optical axis, at nadir."""
    return rotation_from_ypr(0.0, pitch_deg, roll_deg).T @ np.array([0.0, 0.0, -1.0])


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics in pixels; pixel (0, 0) is the centre of the top-left pixel."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_lens(cls, width: int, height: int, focal_mm: float, sensor_mm: float) -> "PinholeCamera":
        """Blender-style (sensor_fit AUTO, square pixels): f = lens / sensor * max(W, H)."""
        f = focal_mm / sensor_mm * max(width, height)
        return cls(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return {"model": "pinhole", "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                   float(d["cx"]), float(d["cy"]))

    def project(self, R_world_from_cam, center_world, pts_world):
        """World points (N, 3) -> pixels (N, 2) and depth along the optical axis (N,)."""
        pc = (np.asarray(pts_world, dtype=np.float64) - center_world) @ np.asarray(R_world_from_cam)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * pc[:, 0] / z + self.cx
            v = self.fy * pc[:, 1] / z + self.cy
        return np.stack([u, v], axis=1), z

    def backproject(self, R_world_from_cam, center_world, uv, depth):
        """Pixels (N, 2) with depth along the optical axis (N,) -> world points (N, 3)."""
        uv = np.asarray(uv, dtype=np.float64)
        d = np.asarray(depth, dtype=np.float64)
        pc = np.stack([(uv[:, 0] - self.cx) / self.fx * d, (uv[:, 1] - self.cy) / self.fy * d, d], axis=1)
        return pc @ np.asarray(R_world_from_cam).T + np.asarray(center_world)


# Distortion coefficients as OpenCV and common camera JSONs name them; a pinhole model cannot honour them.
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2", "s1", "s2", "s3", "s4", "dist", "distortion",
                   "dist_coeffs", "distortion_coefficients")


def _nonzero(value) -> bool:
    try:
        return bool(np.any(np.asarray(value, dtype=float) != 0))
    except (TypeError, ValueError):
        return True  # not numbers: still a distortion model we cannot honour


def camera_from_dict(d: dict, where: str = "camera") -> PinholeCamera:
    """A pinhole camera from JSON: {"model": "pinhole", width, height, fx, fy, cx, cy}, or width, height with
    K (3x3) or focal_mm + sensor_mm; a render sidecar holding such a block under "camera" works too."""
    from .errors import UserError

    if isinstance(d.get("camera"), dict):
        d = d["camera"]
    distortion = sorted(k for k in d if k in DISTORTION_KEYS and _nonzero(d[k]))
    if distortion:
        raise UserError(f"{where}: lens distortion ({', '.join(distortion)}) is not modelled: undistort the image "
                        "first (e.g. cv2.undistort) and give the pinhole intrinsics of the result")
    try:
        if d.get("model", "pinhole") == "orthographic":  # a map's sidecar: QUERY and --map swapped?
            raise UserError(f"{where}: an orthographic camera, as a map's sidecar has; is this a map? (the query "
                            "comes first, the map after --map); a query needs a pinhole camera")
        if d.get("model", "pinhole") != "pinhole":
            raise UserError(f"{where}: camera model {d['model']!r} is not supported; give a pinhole camera")
        pinhole = ("fx", "fy", "cx", "cy")
        if any(k in d for k in pinhole) and not all(k in d for k in pinhole):
            raise UserError(f"{where}: the pinhole intrinsics lack {', '.join(k for k in pinhole if k not in d)} "
                            "(pixels; the principal point of an image W x H px is often (W-1)/2, (H-1)/2)")
        if all(k in d for k in pinhole):
            cam = PinholeCamera.from_dict(d)
        elif "K" in d:
            K = np.asarray(d["K"], dtype=np.float64).reshape(3, 3)
            cam = PinholeCamera(int(d["width"]), int(d["height"]), K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        else:
            cam = PinholeCamera.from_lens(int(d["width"]), int(d["height"]), float(d["focal_mm"]),
                                          float(d["sensor_mm"]))
    except (KeyError, TypeError, ValueError):
        raise UserError(f'{where}: no camera intrinsics; expected {{"model": "pinhole", "width", "height", '
                        '"fx", "fy", "cx", "cy"}, or width, height, focal_mm, sensor_mm') from None
    if not (cam.fx > 0 and cam.fy > 0 and cam.width > 0 and cam.height > 0):
        raise UserError(f"{where}: focal lengths and image size must be positive")
    # a principal point off the image is intrinsics of another image size (or in mm), not a shifted sensor
    if not (-0.5 <= cam.cx <= cam.width - 0.5 and -0.5 <= cam.cy <= cam.height - 0.5):
        raise UserError(f"{where}: principal point ({cam.cx:g}, {cam.cy:g}) px lies off the {cam.width}x{cam.height} "
                        "image; intrinsics in pixels of this image size (often cx = (W-1)/2, cy = (H-1)/2)")
    return cam


# The MARTIAN query camera (the paper's renderer): 640x480, 32 mm lens, 80 mm sensor.
MARTIAN_CAMERA = PinholeCamera.from_lens(640, 480, 32.0, 80.0)


@dataclass(frozen=True)
class OrthoCamera:
    """A nadir orthographic map camera on a `Grid`: depth is measured along -z from `z_top`."""

    grid: Grid
    z_top: float

    def world_to_pixel(self, pts_world):
        col, row = self.grid.world_to_pixel(pts_world[:, 0], pts_world[:, 1])
        return np.stack([col, row], axis=1), self.z_top - pts_world[:, 2]

    def pixel_to_world(self, uv, depth):
        x, y = self.grid.pixel_to_world(uv[:, 0], uv[:, 1])
        return np.stack([x, y, self.z_top - np.asarray(depth)], axis=1)
