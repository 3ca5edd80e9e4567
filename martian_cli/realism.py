"""What real flights add to clean renders: a real camera on the queries and a map older than the flight.

Both act on the renderer's linear radiance, before it becomes an image, and both are off unless a
dataset config turns them on (`[realism]` in `mars-mbl render dataset`'s TOML), so a user who wants
clean renders gets them. Everything is drawn from a generator the caller seeds, so a dataset stays
reproducible. (The third imperfection, a stereo DTM's failures, belongs to the site's products:
`mars-mbl site synth --stereo-failures`.)

Figures and where they come from:
- The camera is Ingenuity's navigation camera as published: 640x480 grayscale, global shutter, 10-bit
  output (Balaram et al. 2018, AIAA SciTech, "Mars Helicopter Technology Demonstrator"; the sensor is an
  OmniVision OV7251, a 10-bit RAW part). Full well, read noise, blur, vignetting and exposure ranges are
  ours: typical of a small-pixel CMOS sensor and a fixed-focus lens on a vibrating airframe.
- The map is a HiRISE ortho: its MTF softens detail below about two pixels, and its SNR is of order 100
  at moderate illumination (McEwen et al. 2007, JGR 112 E05S02). Dust-devil tracks are the common
  surface change between an orbital image and a later flight: dark lanes metres to tens of metres wide
  that form and fade within a Mars year (Balme and Greeley 2006, Space Sci. Rev. 126; Statella et al.
  2012, Icarus 221). Track density and contrast here are ours.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from .errors import UserError
from .frames import Grid

EXPOSURE_PERCENTILE, EXPOSURE_LEVEL = 99.5, 0.9  # the renderer's auto exposure (render_files.to_gray)


def auto_gain(radiance: np.ndarray) -> float:
    """The gain that puts a high percentile of the frame at a fixed level of full scale."""
    vals = radiance[np.isfinite(radiance)][::7]
    p = float(np.percentile(vals, EXPOSURE_PERCENTILE)) if vals.size else 0.0
    return EXPOSURE_LEVEL / p if p > 0 else 1.0


def _range(name: str, lo_hi, lo: float, hi: float) -> None:
    a, b = lo_hi
    if not (lo <= a <= b <= hi):
        raise UserError(f"realism {name} {list(lo_hi)}: need {lo} <= low <= high <= {hi}")


@dataclass(frozen=True)
class CameraModel:
    """A navigation camera: optics blur, vignetting, an auto-exposure that misses, photon and read
    noise, and a 10-bit ADC. Ranges are [low, high], one value drawn per frame."""

    adc_bits: int = 10
    full_well_e: float = 6000.0  # electrons at full scale
    read_noise_e: float = 6.0
    defocus_sigma_px: tuple[float, float] = (0.0, 0.8)  # Gaussian blur of a fixed-focus lens
    motion_blur_px: tuple[float, float] = (0.0, 2.0)  # linear smear during the exposure, any direction
    vignetting: tuple[float, float] = (0.1, 0.3)  # relative loss of light at the image corners (cos^4-like)
    exposure_error_stops: tuple[float, float] = (-0.5, 0.5)

    def check(self) -> None:
        if not 8 <= self.adc_bits <= 16:
            raise UserError(f"realism adc_bits {self.adc_bits}: a sensor of 8-16 bits")
        if self.full_well_e <= 0 or self.read_noise_e < 0:
            raise UserError("realism full_well_e must be positive and read_noise_e non-negative")
        _range("defocus_sigma_px", self.defocus_sigma_px, 0.0, 10.0)
        _range("motion_blur_px", self.motion_blur_px, 0.0, 20.0)
        _range("vignetting", self.vignetting, 0.0, 0.9)
        _range("exposure_error_stops", self.exposure_error_stops, -4.0, 4.0)

    def image(self, radiance: np.ndarray, bits: int, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        """The frame as this camera records it, in a `bits` container (8 or 16), and what was drawn."""
        h, w = radiance.shape
        valid = np.isfinite(radiance)
        x = np.where(valid, radiance, 0.0).astype(np.float32)
        sigma = rng.uniform(*self.defocus_sigma_px)
        length = rng.uniform(*self.motion_blur_px)
        angle = rng.uniform(0.0, 180.0)
        vig = rng.uniform(*self.vignetting)
        stops = rng.uniform(*self.exposure_error_stops)
        if sigma > 0.05:
            x = cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        if length > 0.5:
            x = cv2.filter2D(x, -1, _line_kernel(length, angle), borderType=cv2.BORDER_REFLECT)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - 0.5 * (w - 1)) ** 2 + (yy - 0.5 * (h - 1)) ** 2) / (0.25 * (w * w + h * h))
        x *= 1.0 - vig * r2  # r2 = 1 at the corners
        gain = auto_gain(np.where(valid, radiance, np.nan)) * 2.0 ** stops
        electrons = np.clip(x * gain, 0.0, None) * self.full_well_e
        electrons = rng.poisson(electrons).astype(np.float32) + rng.normal(0.0, self.read_noise_e, (h, w))
        full = 2 ** self.adc_bits - 1
        dn = np.clip(np.rint(electrons / self.full_well_e * full), 0, full)  # the ADC's levels
        out_full = 2 ** bits - 1
        img = np.rint(dn * (out_full / full)).astype(np.uint8 if bits == 8 else np.uint16)
        return img, {"mode": "camera model", "model": asdict(self), "gain": gain, "bits": bits,
                     "drawn": {"defocus_sigma_px": sigma, "motion_blur_px": length, "motion_angle_deg": angle,
                               "vignetting": vig, "exposure_error_stops": stops},
                     "definition": "pixel / (2^bits - 1) ~ gain * 2^stops * radiance * vignetting, blurred, "
                                   "with photon and read noise at the sensor's ADC levels"}


def _line_kernel(length: float, angle_deg: float) -> np.ndarray:
    """A normalised line of `length` pixels at `angle_deg` (motion blur)."""
    size = int(math.ceil(length)) | 1
    k = np.zeros((size, size), np.float32)
    c = 0.5 * (size - 1)
    dx, dy = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    for t in np.linspace(-0.5 * length, 0.5 * length, 4 * size):
        k[int(round(c + t * dy)), int(round(c + t * dx))] += 1.0
    return k / k.sum()


@dataclass(frozen=True)
class MapAging:
    """An orbital map imaged before the flight: the camera's MTF and noise, and dust-devil tracks the
    flight no longer sees. Tracks are drawn in world coordinates from the dataset seed, so every map of
    a site carries the same ones (one orbital epoch, rendered under several suns)."""

    mtf_sigma_m: float = 0.15  # Gaussian blur on the ground (about 0.6 px of a 0.25 m ortho)
    snr: float = 100.0  # at the frame's bright level
    tracks_per_km2: float = 30.0
    track_length_m: tuple[float, float] = (100.0, 600.0)
    track_width_m: tuple[float, float] = (2.0, 12.0)
    track_contrast: tuple[float, float] = (0.03, 0.12)  # the relative darkening of a track

    def check(self) -> None:
        if self.mtf_sigma_m < 0 or self.snr <= 0 or self.tracks_per_km2 < 0:
            raise UserError("realism: mtf_sigma_m and tracks_per_km2 must be >= 0 and snr > 0")
        _range("track_length_m", self.track_length_m, 1.0, 1e5)
        _range("track_width_m", self.track_width_m, 0.1, 1e3)
        _range("track_contrast", self.track_contrast, 0.0, 0.9)

    def tracks(self, grid: Grid, bounds: tuple[float, float, float, float], seed: int) -> np.ndarray:
        """Darkening factor 0..1 of every pixel of `grid`, from tracks drawn over the site's `bounds`."""
        rng = np.random.default_rng([seed, 0x7AC])
        xmin, ymin, xmax, ymax = bounds
        count = rng.poisson(self.tracks_per_km2 * (xmax - xmin) * (ymax - ymin) / 1e6)
        out = np.zeros(grid.shape, np.float32)
        for _ in range(count):
            length, width = rng.uniform(*self.track_length_m), rng.uniform(*self.track_width_m)
            contrast = rng.uniform(*self.track_contrast)
            heading = rng.uniform(0.0, 2 * math.pi)
            turn = np.cumsum(rng.normal(0.0, 0.08, 64))  # a meandering path, as a vortex wanders
            step = length / 64
            x = rng.uniform(xmin, xmax) + np.cumsum(step * np.cos(heading + turn))
            y = rng.uniform(ymin, ymax) + np.cumsum(step * np.sin(heading + turn))
            cols = (x - grid.x0) / grid.res
            rows = (grid.y0 - y) / grid.res
            pts = np.round(np.stack([cols, rows], 1) * 16).astype(np.int32)  # 4 fractional bits
            lane = np.zeros(grid.shape, np.float32)
            cv2.polylines(lane, [pts], False, 1.0, max(1, int(round(width / grid.res))), cv2.LINE_AA, shift=4)
            np.maximum(out, contrast * lane, out=out)
        soft = max(0.5, 0.25 * self.track_width_m[0] / grid.res)  # tracks have diffuse edges
        return cv2.GaussianBlur(out, (0, 0), soft)

    def image(self, radiance: np.ndarray, grid: Grid, bounds, bits: int, seed: int,
              rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        """The map as the orbiter recorded it, in a `bits` container, and what was applied."""
        valid = np.isfinite(radiance)
        x = np.where(valid, radiance, 0.0).astype(np.float32)
        x *= 1.0 - self.tracks(grid, bounds, seed)
        sigma = self.mtf_sigma_m / grid.res
        if sigma > 0.05:
            x = cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        gain = auto_gain(np.where(valid, radiance, np.nan))
        v = x * gain
        v = v + rng.normal(0.0, EXPOSURE_LEVEL / self.snr, v.shape).astype(np.float32)
        full = 2 ** bits - 1
        img = np.clip(np.rint(v * full), 0, full).astype(np.uint8 if bits == 8 else np.uint16)
        img[~valid] = 0
        return img, {"mode": "map aging", "model": asdict(self), "gain": gain, "bits": bits,
                     "definition": "pixel / (2^bits - 1) = gain * radiance * (1 - tracks), MTF-blurred, plus noise"}


@dataclass(frozen=True)
class Realism:
    """Which imperfections a dataset's renders carry (both off: the renderer's clean frames)."""

    camera: CameraModel | None = None
    map_aging: MapAging | None = None

    def check(self) -> None:
        for part in (self.camera, self.map_aging):
            if part is not None:
                part.check()

    def to_dict(self) -> dict:
        return {"camera": asdict(self.camera) if self.camera else None,
                "map_aging": asdict(self.map_aging) if self.map_aging else None}


def realism_from_dict(d: dict | None) -> Realism:
    """`[realism]` of a dataset TOML: `camera = true` / `map_aging = true`, or a table of overrides."""
    if not d:
        return Realism()
    unknown = sorted(set(d) - {"camera", "map_aging"})
    if unknown:
        raise UserError(f"[realism]: unknown key(s) {unknown}; known: camera, map_aging")

    def part(cls, v):
        if v is False or v is None:
            return None
        if v is True:
            return cls()
        if isinstance(v, dict):
            try:
                return cls(**{k: tuple(x) if isinstance(x, list) else x for k, x in v.items()})
            except TypeError as exc:
                raise UserError(f"[realism]: {exc}") from None
        raise UserError(f"[realism] {cls.__name__}: true, false or a table of its fields")

    r = Realism(part(CameraModel, d.get("camera")), part(MapAging, d.get("map_aging")))
    r.check()
    return r
