"""Relight a map to another sun from its DTM: the strong, simple illumination baseline.

Image model (as `martian_cli.shading`): map = albedo * (direct(map sun) * lit + sky). Dividing by the
map's shading and multiplying by the target's is exact on the DTM the image was rendered from. On a
product DTM (3 m effective resolution, ~0.25 m noise, holes) and an ortho that carries acquisition
shading of relief the DTM cannot resolve it is not. The method works in log space, steps switched by
`RelightConfig` (docs/relight.md measures what each buys):

1. `dtm_sigma_m`: smooth the DTM (slope noise);
2. `split_sigma_m`: apply only the low frequencies of the shading ratio, keeping the map's high
   frequencies (albedo texture and shading of relief the DTM cannot resolve) as they are;
3. `slope_sigma_deg`: shrink the shading ratio towards flat ground's where the slope is uncertain
   (a posterior mean from the ratio's slope sensitivity); DTM holes get flat ground, no confidence;
4. `shadows`: the map's shadows (pixels much darker than lit ground of their local albedo would be:
   the DTM's shadows and rocks' alike) hold no direct-sun signal, so their albedo is filled from lit
   neighbours (texture kept) and marked low confidence; the target's cast shadows from the DTM are
   applied sharp, with the penumbra the DTM's height error gives;
5. `hf_relight`: replaces step 2's "keep": the ratio is applied at full resolution and the high
   frequencies of what it leaves unexplained (map / DTM shading: albedo texture plus the shading of
   unresolved relief under the map sun) are relit by linear shape-from-shading, in the Fourier
   domain: shading of slopes along the map sun's azimuth becomes shading along the target's, with a
   Wiener split between isotropic texture (kept) and directional shading (relit) fitted to the
   map's own spectrum.

Relighting to (nearly) the map's own sun is the identity: the shadow step fades in as the suns part.
The DTM-side fields are computed on a coarse work grid (`work_res_m`) and upsampled; the map-side
steps run in overlapping tiles, so a 4000 x 4000 map relights in seconds with bounded memory.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy import fft as sp_fft

from .errors import UserError
from .fileio import check_outputs, check_writable, read_json
from .filters import fill_nearest, gaussian_blur, normalized_blur
from .frames import sun_direction
from .geotiff import check_elevation_raster, read_geotiff, read_grid, write_geotiff
from .layout import SITE_FILES, SITE_JSON, sidecar_of
from .shading import MODELS, cast_shadows, hillshade
from .site import resample_to
from .sun import check_sun, daytime_sun

TILE = 1024  # map-side tiles (plus a halo) bound the memory of the fine-grid steps
STRIP_ROWS = 512
HF_REACH = 8.0  # the spectral filter's kernel reaches about this many split sigmas: tile halo and padding


@dataclass(frozen=True)
class RelightConfig:
    """How to relight; the defaults are the robust method, `NAIVE` the plain shading ratio."""

    model: str = "lambert"  # shading law: "lambert" or "lommel_seeliger" (martian_cli.shading.MODELS)
    sky: float = 0.05  # sky irradiance relative to a sun facing the surface (as shading.shade)
    dtm_sigma_m: float = 0.5  # step 1: Gaussian smoothing of the DTM, metres (0 = off)
    split_sigma_m: float = 2.0  # step 2: Gaussian scale of the low/high-frequency split, metres (0 = off)
    slope_sigma_deg: float = 1.0  # step 3: slope uncertainty of the smoothed DTM, degrees (0 = off)
    shadows: bool = True  # step 4: map-shadow fill, sharp target shadows
    hf_relight: bool = True  # step 5: relight the high frequencies by linear shape-from-shading
    hf_gain_max: float = 3.0  # cap on the high frequencies' gain (a lower target sun asks for > 1)
    height_sigma_m: float = 0.25  # DTM height error: sets the target shadows' penumbra, metres
    fill_sigma_m: float = 1.5  # scale of the albedo fill in map shadows and of the shadow test, metres
    shadow_keep_deg: float = 5.0  # suns closer than about this keep the map's own shadows, degrees
    work_res_m: float = 0.5  # DTM-derived fields are computed on this grid (>= the map's), metres
    keep_exposure: bool = True  # scale the output to the input's mean brightness

    @property
    def reach_m(self) -> float:
        """How far in from outside an area the relight's filters reach, metres: relight that much more."""
        return max(HF_REACH * self.split_sigma_m, 3.0 * self.dtm_sigma_m, 3.0 * self.fill_sigma_m)

    def validate(self) -> None:
        if self.model not in MODELS:
            raise UserError(f"unknown shading model {self.model!r}; choose one of {', '.join(MODELS)}")
        if not 0.0 < self.sky < 1.0:
            raise UserError(f"sky term {self.sky} must be in (0, 1): shadows need some light to divide by")
        for name in ("dtm_sigma_m", "split_sigma_m", "slope_sigma_deg", "height_sigma_m", "work_res_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise UserError(f"relight {name} = {v} must be a finite number >= 0")
        for name in ("fill_sigma_m", "hf_gain_max", "shadow_keep_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise UserError(f"relight {name} = {v} must be > 0")
        if self.hf_relight and self.split_sigma_m <= 0:
            raise UserError("hf_relight needs a low/high-frequency split (split_sigma_m > 0)")


NAIVE = RelightConfig(dtm_sigma_m=0.0, split_sigma_m=0.0, slope_sigma_deg=0.0, shadows=False, hf_relight=False,
                      work_res_m=0.0)
_D = RelightConfig()
# The method's steps in order, each adding one to the previous, at the map's resolution: what
# mbl/bench/relight_eval.py measures (the default adds the 0.5 m work grid).
STEPS = {
    "naive": NAIVE,
    "+dtm_smoothing": replace(NAIVE, dtm_sigma_m=_D.dtm_sigma_m),
    "+lf_hf_split": replace(NAIVE, dtm_sigma_m=_D.dtm_sigma_m, split_sigma_m=_D.split_sigma_m),
    "+slope_weighting": replace(NAIVE, dtm_sigma_m=_D.dtm_sigma_m, split_sigma_m=_D.split_sigma_m,
                                slope_sigma_deg=_D.slope_sigma_deg),
    "+shadow_handling": replace(_D, hf_relight=False, work_res_m=0.0),
    "+hf_relight": replace(_D, work_res_m=0.0),
}


# ---------------------------------------------------------------------------------- array helpers

def _block_mean(a: np.ndarray, f: int, fn=None) -> np.ndarray:
    """NaN-aware mean over f x f blocks (edges padded by replication) of fn(a), in strips."""
    h, w = a.shape
    hc, wc = -(-h // f), -(-w // f)
    out = np.empty((hc, wc), np.float32)
    step = max(1, STRIP_ROWS // f) * f
    for r0 in range(0, h, step):
        strip = a[r0:r0 + step].astype(np.float32)
        strip = fn(strip) if fn is not None else strip
        rows = -(-strip.shape[0] // f)
        strip = np.pad(strip, ((0, rows * f - strip.shape[0]), (0, wc * f - w)), mode="edge")
        blocks = strip.reshape(rows, f, wc, f)
        if f == 1 or np.isfinite(blocks).all():
            out[r0 // f:r0 // f + rows] = blocks.mean(axis=(1, 3))
            continue
        valid = np.isfinite(blocks)
        n = valid.sum(axis=(1, 3))
        s = np.where(valid, blocks, 0.0).sum(axis=(1, 3))
        out[r0 // f:r0 // f + rows] = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    return out


def _upsample(a: np.ndarray, f: int, rows: slice, cols: slice) -> np.ndarray:
    """Bilinear values of a coarse field (f fine pixels per coarse pixel) at fine rows x cols."""
    r = (np.arange(rows.start, rows.stop, dtype=np.float32) + 0.5) / f - 0.5
    c = (np.arange(cols.start, cols.stop, dtype=np.float32) + 0.5) / f - 0.5
    mx = np.ascontiguousarray(np.broadcast_to(c[None, :], (len(r), len(c))))
    my = np.ascontiguousarray(np.broadcast_to(r[:, None], (len(r), len(c))))
    return cv2.remap(a, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _slope_gain(sun, cfg: RelightConfig) -> float:
    """|d log(shading) / d slope| of flat ground for a slope rising towards the sun (model-agnostic)."""
    eps = 0.02
    x = np.arange(3, dtype=np.float32)
    el, az = sun
    up = np.float32(math.sin(math.radians(az))) * x[None, :] - np.float32(math.cos(math.radians(az))) * x[:, None]
    # a plane whose height rises by eps per metre towards the sun's azimuth (rows go south)
    v = [math.log(float(hillshade(s * eps * up, 1.0, el, az, cfg.model)[1, 1]) + cfg.sky) for s in (1.0, -1.0)]
    return abs(v[0] - v[1]) / (2 * eps)


# ------------------------------------------------------------------------------------- DTM side

@dataclass
class _Fields:
    """Work-grid fields of the DTM side (f fine pixels per work pixel)."""

    f: int
    delta: np.ndarray  # log brightness change from the DTM: shading ratio (+ target shadows)
    conf: np.ndarray  # confidence 0..1
    log_m: np.ndarray  # log map shading (weighted; without cast shadows in shadow mode)
    albedo: np.ndarray | None = None  # local log albedo of lit ground, filled into shadows


def _dtm_fields(z, hole, Lc, res, map_sun, target_sun, cfg: RelightConfig, f: int, keep: float) -> _Fields:
    sky = np.float32(cfg.sky)
    (el_m, az_m), (el_t, az_t) = map_sun, target_sun
    direct_m = hillshade(z, res, el_m, az_m, cfg.model)
    direct_t = hillshade(z, res, el_t, az_t, cfg.model)
    cast_m = cast_shadows(z, res, el_m, az_m)
    cast_t = cast_shadows(z, res, el_t, az_t)
    flat = np.zeros((3, 3), np.float32)
    flat_m = float(np.log(hillshade(flat, 1.0, el_m, az_m, cfg.model)[1, 1] + sky))
    flat_t = float(np.log(hillshade(flat, 1.0, el_t, az_t, cfg.model)[1, 1] + sky))
    if cfg.shadows:  # cast shadows are handled apart below: these logs are of unshadowed shading
        log_m, log_t = np.log(direct_m + sky), np.log(direct_t + sky)
    else:
        log_m, log_t = np.log(direct_m * ~cast_m + sky), np.log(direct_t * ~cast_t + sky)

    w = np.where(hole, np.float32(0.0), np.float32(1.0))
    if cfg.slope_sigma_deg > 0:
        w = w * _slope_weight(z, res, map_sun, target_sun, cfg, log_t - log_m, flat_t - flat_m, hole)
    log_m = w * log_m + (1.0 - w) * np.float32(flat_m)
    log_t = w * log_t + (1.0 - w) * np.float32(flat_t)
    # keep-HF mode applies only the low frequencies of the ratio; in hf_relight mode the map's
    # high frequencies are relit on the map side, after the DTM's own shading is divided out
    split_px = 0.0 if cfg.hf_relight else cfg.split_sigma_m / res
    delta = gaussian_blur(log_t - log_m, split_px)
    if not cfg.shadows:
        return _Fields(f, delta.astype(np.float32), w.astype(np.float32), log_m.astype(np.float32))

    # target: cast shadows applied sharp, with the penumbra that the DTM's height error casts
    lit_t = gaussian_blur((~cast_t).astype(np.float32), _penumbra_px(cfg, el_t, res))
    direct_t_low = np.maximum(gaussian_blur(np.exp(log_t) - sky, split_px), 0.0)
    delta = delta + (1.0 - keep) * (np.log(direct_t_low * lit_t + sky) - np.log(direct_t_low + sky))
    conf = w * (1.0 - 2.0 * (1.0 - keep) * lit_t * (1.0 - lit_t))  # halved in the middle of a penumbra

    # map: the local albedo of lit ground (not in the DTM's cast or self shadows), to test for and
    # fill the image's shadows with
    lit_m = gaussian_blur((~cast_m).astype(np.float32), _penumbra_px(cfg, el_m, res))
    lit_m = lit_m * np.clip(direct_m / (2.0 * sky), 0.0, 1.0)
    albedo = Lc - log_m  # log albedo where lit
    fill_px = cfg.fill_sigma_m / res
    lit_w = lit_m * lit_m * np.maximum(w, 0.05)
    a_local, density = normalized_blur(albedo, lit_w, fill_px)
    a_wide, _ = normalized_blur(albedo, lit_w, 8.0 * fill_px)  # for shadows much wider than the fill scale
    a_fill = np.where(density > 0.05, a_local, a_wide)
    return _Fields(f, delta.astype(np.float32), conf.astype(np.float32), log_m.astype(np.float32),
                   a_fill.astype(np.float32))


def _penumbra_px(cfg: RelightConfig, el: float, res: float) -> float:
    return min(cfg.height_sigma_m / math.tan(math.radians(el)), 3.0) / res


def _slope_weight(z, res, map_sun, target_sun, cfg, r, r_flat, hole):
    """Posterior weight of the DTM's log ratio against the flat-ground ratio, from slope uncertainty.

    The ratio's error is its slope sensitivity (finite differences with tilted planes added to the DTM,
    so any shading law works) times the slope uncertainty; the prior spread is how much the ratio
    varies across the map beyond that error.
    """
    sky = np.float32(cfg.sky)
    sig = math.tan(math.radians(cfg.slope_sigma_deg))
    eps = 0.02
    h, w = z.shape
    var = np.zeros(z.shape, np.float32)
    for plane in (np.arange(w, dtype=np.float32)[None, :] * np.float32(res),  # +x east
                  np.arange(h, dtype=np.float32)[:, None] * np.float32(-res)):  # +y north = -row
        diff = []
        for s in (eps, -eps):
            zt = z + np.float32(s) * plane
            diff.append(np.log(hillshade(zt, res, *target_sun, cfg.model) + sky)
                        - np.log(hillshade(zt, res, *map_sun, cfg.model) + sky))
        var += ((diff[0] - diff[1]) * np.float32(sig / (2 * eps))) ** 2
    valid = ~hole
    prior = 1e-4
    if valid.any():
        prior = max(float(np.mean((r[valid] - r_flat) ** 2)) - float(np.mean(var[valid])), prior)
    return np.where(hole, 0.0, prior / (prior + var)).astype(np.float32)


# ------------------------------------------------------------------------------------- map side

def _shadow_threshold(map_sun, cfg: RelightConfig) -> float:
    """Log ratio below which a pixel is in shadow: halfway (in log) between lit flat ground and sky."""
    flat = float(hillshade(np.zeros((3, 3), np.float32), 1.0, *map_sun, cfg.model)[1, 1])
    return 0.5 * math.log(cfg.sky / (flat + cfg.sky))


def _unshadow(L, fl: _Fields, rows, cols, thr, cfg: RelightConfig, res_m: float):
    """The map with its shadows filled by lit-equivalent brightness, and the shadow share 0..1.

    A shadow is where the image is much darker than lit ground of the local albedo would be (the
    image shows where shadows are; the DTM misplaces their edges and misses rocks'). Filling from
    lit neighbours, rather than dividing by the sky term, does not depend on knowing the sky light.
    """
    f = fl.f
    log_m = _upsample(fl.log_m, f, rows, cols)
    albedo = _upsample(fl.albedo, f, rows, cols)
    dark = ((L - log_m - albedo) < thr).astype(np.float32)
    # a rock's shadow is compact: drop isolated dark pixels (noise, dark albedo speckle)
    s = cv2.morphologyEx(dark, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    L_shadow, _ = normalized_blur(L, s + 1e-3, cfg.fill_sigma_m / res_m / 2.0)  # the shadow's own mean brightness
    filled = albedo + log_m + (L - L_shadow)  # lit albedo and shading, the shadow's texture kept
    return (1.0 - s) * L + s * filled, s


def _hf_filter_params(hf_tiles, map_sun, target_sun, cfg: RelightConfig):
    """Fit the map's high-frequency power P(k) = a + b cos^2(k, map sun): a isotropic (texture), b shading."""
    rows, cols = [], []
    for hf in hf_tiles:
        P = np.abs(sp_fft.rfft2(hf)) ** 2
        cm, _, kn = _k_cosines(hf.shape, map_sun, target_sun)
        band = (kn > 0.02) & (kn < 0.45)
        rows.append(np.stack([np.ones(band.sum()), cm[band] ** 2], 1))
        cols.append(P[band] / hf.size)
    A, y = np.concatenate(rows), np.concatenate(cols)
    (a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
    gm = _slope_gain(map_sun, cfg)  # 0 for a map sun at the zenith: no slope shading to relight (b ~ 0)
    g = min(_slope_gain(target_sun, cfg) / gm, cfg.hf_gain_max) if gm > 0 else cfg.hf_gain_max
    return max(float(a), 1e-12), max(float(b), 0.0), g


def _k_cosines(shape, map_sun, target_sun, nyquist: bool = False):
    """cos(angle) between each rfft2 frequency and each sun's horizontal direction, and |k| (cycles/px)
    or, with `nyquist`, max(|kx|, |ky|) (0.5 on the Nyquist edge)."""
    ky = np.fft.fftfreq(shape[0]).astype(np.float32)[:, None]
    kx = np.fft.rfftfreq(shape[1]).astype(np.float32)[None, :]
    kn = np.hypot(kx, ky)
    safe = np.where(kn > 0, kn, 1.0)

    def cos_to(sun):
        az = math.radians(sun[1])  # world (east, north) = (col, -row) frequency components
        return (kx * np.float32(math.sin(az)) - ky * np.float32(math.cos(az))) / safe

    return cos_to(map_sun), cos_to(target_sun), np.maximum(np.abs(kx), np.abs(ky)) if nyquist else kn


def _hf_relight(hf, params, map_sun, target_sun, pad: int):
    """Wiener estimate of the target's high frequencies: texture kept, shading along the map sun relit."""
    a, b, g = params
    padded = np.pad(hf, pad, mode="reflect")  # the FFT wraps around: keep the far edge away
    cm, ct, nyq = _k_cosines(padded.shape, map_sun, target_sun, nyquist=True)
    H = (a + b * g * cm * ct) / (a + b * cm * cm)
    # a direction-dependent H jumps across the Nyquist edge of the periodic spectrum, which gives a
    # long-tailed kernel (seams between tiles): fade it to 1 over the top 40% of the band
    t = np.clip((0.5 - nyq) / 0.2, 0.0, 1.0)
    H = 1.0 + t * t * (3.0 - 2.0 * t) * (H - 1.0)
    out = sp_fft.irfft2(sp_fft.rfft2(padded) * H, s=padded.shape)
    return out[pad:-pad, pad:-pad].astype(np.float32)


# ------------------------------------------------------------------------------------- the method

def relight(map_img: np.ndarray, dtm_on_map_grid: np.ndarray, res_m: float, map_sun, target_sun,
            config: RelightConfig = RelightConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Relight `map_img` (lit by `map_sun`) to `target_sun` with the DTM on the same grid.

    map_img: 2-D grayscale (uint8/uint16 DN or float; NaN = no data); dtm_on_map_grid: float32
    metres on the same grid, NaN no-data; res_m: metres per pixel; suns: (elevation, compass azimuth)
    degrees. Returns (relit image of the map's dtype and exposure, confidence float32 0..1).
    """
    config.validate()
    img = np.asarray(map_img)
    dtm = np.asarray(dtm_on_map_grid, dtype=np.float32)
    if img.ndim != 2:
        raise UserError(f"the map must be a 2-D grayscale image, got shape {img.shape}")
    if dtm.shape != img.shape:
        raise UserError(f"the DTM ({dtm.shape}) is not on the map's grid ({img.shape}); resample it first")
    if not (math.isfinite(res_m) and res_m > 0):
        raise UserError(f"map resolution {res_m} m/px must be > 0")
    map_sun = check_sun(map_sun, "map sun")
    target_sun = check_sun(target_sun, "target sun")
    if not np.isfinite(dtm).any():
        raise UserError("the DTM has no valid elevation over the map; give a DTM that covers it")
    valid = np.isfinite(img) if img.dtype.kind == "f" else np.ones(img.shape, bool)
    if not valid.any():
        raise UserError("the map has no valid pixels")
    cfg = config
    is_int = img.dtype.kind in "ui"
    eps = np.float32(0.5 if is_int else max(float(np.nanmax(img)), 1e-12) * 1e-3)

    def log_img(a):
        a = a.astype(np.float32)
        return np.log(np.maximum(np.where(np.isfinite(a), a, 0.0), 0.0) + eps)

    # DTM side, on the work grid
    f = max(1, int(cfg.work_res_m / res_m + 1e-6))
    res = res_m * f
    z = _block_mean(dtm, f)
    hole = ~np.isfinite(z)
    z = fill_nearest(z)
    z = gaussian_blur(z - np.float32(z.mean()), cfg.dtm_sigma_m / res)  # relative heights keep float32 precision
    Lc = _block_mean(img, f, log_img) if cfg.shadows else None
    # near-identical suns: the map's own shadows are still right (and relighting to the map's sun is
    # the identity); the shadow step fades in as the suns part
    keep = math.exp(-(_sun_angle_deg(map_sun, target_sun) / cfg.shadow_keep_deg) ** 2)
    fields = _dtm_fields(z, hole, Lc, res, map_sun, target_sun, cfg, f, keep)

    # map side, in tiles with a halo wide enough for the split's blur and the spectral filter
    split_px = cfg.split_sigma_m / res_m
    hf_pad = int(math.ceil(HF_REACH * split_px))
    halo = int(math.ceil(max(4.0 * split_px, 2.0 * cfg.fill_sigma_m / res_m, 8.0))) + (hf_pad if cfg.hf_relight else 0)
    thr = _shadow_threshold(map_sun, cfg)
    h, w = img.shape

    def map_side(rows: slice, cols: slice):
        """(log relit without the high-frequency change, high frequencies of the albedo estimate, shadow)."""
        L = log_img(img[rows, cols])
        shadow = None
        if cfg.shadows:
            L_unshadowed, shadow = _unshadow(L, fields, rows, cols, thr, cfg, res_m)
            L = keep * L + (1.0 - keep) * L_unshadowed
            shadow = (1.0 - keep) * shadow
        out = L + _upsample(fields.delta, f, rows, cols)
        if not cfg.hf_relight:
            return out, None, shadow
        albedo = L - _upsample(fields.log_m, f, rows, cols)  # what the DTM's shading does not explain
        return out, albedo - gaussian_blur(albedo, split_px), shadow

    params = None
    if cfg.hf_relight:
        samples = [map_side(slice(r0, r0 + min(512, h)), slice(c0, c0 + min(512, w)))[1]
                   for r0, c0 in _sample_tiles(h, w, 512)]
        params = _hf_filter_params(samples, map_sun, target_sun, cfg)

    relit = np.empty((h, w), np.float32)
    confidence = np.empty((h, w), np.float32)
    for r0 in range(0, h, TILE):
        for c0 in range(0, w, TILE):
            r1, c1 = min(h, r0 + TILE), min(w, c0 + TILE)
            R = slice(max(0, r0 - halo), min(h, r1 + halo))
            C = slice(max(0, c0 - halo), min(w, c1 + halo))
            out, hf, shadow = map_side(R, C)
            if hf is not None:
                out = out + _hf_relight(hf, params, map_sun, target_sun, hf_pad) - hf
            conf = np.clip(_upsample(fields.conf, f, R, C), 0.0, 1.0)
            if shadow is not None:
                conf = conf * (1.0 - 0.8 * shadow)
            inner = (slice(r0 - R.start, r1 - R.start), slice(c0 - C.start, c1 - C.start))
            relit[r0:r1, c0:c1] = np.exp(out[inner]) - eps
            confidence[r0:r1, c0:c1] = conf[inner]

    relit = np.where(valid, np.maximum(relit, 0.0), np.nan)
    confidence[~valid] = 0.0
    if cfg.keep_exposure:
        scale = float(np.nansum(img, dtype=np.float64)) / max(float(np.nansum(relit, dtype=np.float64)), 1e-12)
        relit *= np.float32(scale)
    if is_int:
        return np.clip(np.round(np.nan_to_num(relit)), 0, np.iinfo(img.dtype).max).astype(img.dtype), confidence
    return relit.astype(np.float32), confidence


def _sun_angle_deg(a, b) -> float:
    """Angle between two sun directions, degrees."""
    return math.degrees(math.acos(float(np.clip(np.dot(sun_direction(*a), sun_direction(*b)), -1.0, 1.0))))


def _sample_tiles(h: int, w: int, size: int) -> list[tuple[int, int]]:
    """Up to 4 tile origins spread over the map, for the global spectral fit."""
    rs = sorted({max(0, min(h - size, int(h * q - size / 2))) for q in (0.3, 0.7)})
    cs = sorted({max(0, min(w - size, int(w * q - size / 2))) for q in (0.3, 0.7)})
    return [(r, c) for r in rs for c in cs]


# ------------------------------------------------------------------------------------------- files

def relight_geotiff(map_path: str | os.PathLike, dtm_path: str | os.PathLike, out_path: str | os.PathLike,
                    map_sun=None, target_sun=None, utc: str | None = None, date: str | None = None,
                    lmst: str | None = None, lat: float | None = None, lon: float | None = None,
                    confidence_path: str | os.PathLike | None = None,
                    config: RelightConfig = RelightConfig()) -> dict:
    """Relight a map GeoTIFF with a DTM GeoTIFF (same CRS, covering it) and write both results.

    The map's sun is `map_sun` (EL, AZ) or read by `map_sun_from_metadata`; the target's is
    `target_sun`, or Mars24 at `utc` / `date` + `lmst` at `lat`, `lon` (default: the map's centre from
    its georeferencing). Writes the relit map (the map's dtype, grid and CRS) to `out_path` and the
    confidence (float32 0..1) to `confidence_path` (default `<out>_confidence.tif`); everything is
    checked before anything is written. Returns a summary (suns, paths, grid, seconds).
    """
    t0 = time.perf_counter()
    config.validate()
    map_path, dtm_path, out_path = Path(map_path), Path(dtm_path), Path(out_path)
    if out_path.suffix.lower() not in (".tif", ".tiff"):
        raise UserError(f"--out {out_path}: give a .tif path for the relit GeoTIFF")
    conf_path = Path(confidence_path) if confidence_path else out_path.with_name(out_path.stem + "_confidence.tif")
    if conf_path.resolve() == out_path.resolve():
        raise UserError(f"the confidence raster would overwrite the relit map at {out_path}; give another path")
    check_outputs({"--out": out_path, "--confidence": conf_path}, [map_path, dtm_path])
    check_writable(out_path, "--out")
    check_writable(conf_path, "--confidence")
    grid = read_grid(map_path)
    dtm_grid = read_grid(dtm_path)
    check_elevation_raster(dtm_path)
    if not dtm_grid.crs.same_as(grid.crs):
        raise UserError(f"{dtm_path} is in another CRS ({dtm_grid.crs.to_dict()}) than the map "
                        f"({grid.crs.to_dict()}); reproject the DTM onto the map's CRS first")
    window = _covering_window(dtm_grid, grid.bounds)
    if window is None:
        xmin, ymin, xmax, ymax = grid.bounds
        dx0, dy0, dx1, dy1 = dtm_grid.bounds
        raise UserError(f"{dtm_path} (x {dx0:.1f}..{dx1:.1f}, y {dy0:.1f}..{dy1:.1f} m) does not cover the map "
                        f"(x {xmin:.1f}..{xmax:.1f}, y {ymin:.1f}..{ymax:.1f} m); give a DTM of the whole map area")

    if map_sun is None:
        map_sun = map_sun_from_metadata(map_path)
        if map_sun is None:
            raise UserError(f"{map_path}: no acquisition sun in its metadata (no {sidecar_of(map_path).name} "
                            "with a sun, no site.json baked_sun, no PDS3 label); give --map-sun EL,AZ")
    map_sun = check_sun(map_sun, "map sun")
    timed = utc is not None or date is not None or lmst is not None
    if target_sun is not None and timed:
        raise UserError("give the flight's sun either as --query-sun EL,AZ or as a time (--utc, or --date with "
                        "--lmst), not both")
    when = None
    if target_sun is None:
        if not timed:
            raise UserError("give the flight's sun as --query-sun EL,AZ, or as --utc, or as --date with --lmst")
        if lat is None or lon is None:
            lat, lon = (float(v) for v in grid.crs.to_latlon(*grid.center))
        sun = daytime_sun(lat, lon, utc=utc, date=date, lmst=lmst, where=f", {lat:.3f} N {lon:.3f} E")
        target_sun = sun.el_az
        when = {"utc": sun.when["utc"], "lmst": sun.when["lmst"], "lat_deg": lat, "lon_east_deg": lon}
    target_sun = check_sun(target_sun, "query sun")

    image = read_geotiff(map_path)
    dtm = resample_to(read_geotiff(dtm_path, window, elevation=True), grid)
    relit, conf = relight(image.data, dtm, grid.res, map_sun, target_sun, config)
    write_geotiff(out_path, relit, grid)
    write_geotiff(conf_path, conf, grid)
    return {"map": str(map_path), "dtm": str(dtm_path), "out": str(out_path), "confidence": str(conf_path),
            "map_sun": list(map_sun), "target_sun": list(target_sun), "when": when,
            "size_px": [grid.width, grid.height], "res_m": grid.res,
            "confident_fraction": float((conf > 0.5).mean()), "seconds": time.perf_counter() - t0}


def _covering_window(dtm_grid, bounds) -> tuple[int, int, int, int] | None:
    """The DTM pixel window (col0, row0, w, h) whose centres cover `bounds` for bilinear sampling, or None."""
    xmin, ymin, xmax, ymax = bounds
    c0, r0 = dtm_grid.world_to_pixel(xmin, ymax)
    c1, r1 = dtm_grid.world_to_pixel(xmax, ymin)
    tol = 0.5 + 1e-6  # a map edge half a DTM post outside the outer centres still samples (edge replication)
    if c0 < -tol or r0 < -tol or c1 > dtm_grid.width - 1 + tol or r1 > dtm_grid.height - 1 + tol:
        return None
    a, b = max(0, math.floor(c0) - 1), max(0, math.floor(r0) - 1)
    c, d = min(dtm_grid.width, math.ceil(c1) + 2), min(dtm_grid.height, math.ceil(r1) + 2)
    return a, b, c - a, d - b


# ---------------------------------------------------------------------------------- map's sun

def map_sun_from_metadata(path: str | os.PathLike) -> tuple[float, float] | None:
    """The acquisition sun (elevation, compass azimuth) of a map, or None where nothing records it.

    Looks, in order, at: the render JSON beside a map (`<map>.json`, "sun": {"elevation_deg",
    "azimuth_deg"}, compass azimuth, as martian_cli.render writes it); the `site.json` beside a
    synthetic site's `ortho.tif` with baked shading (provenance.products.ortho.baked_sun); a PDS3
    label (`path` itself if it is an .LBL/.IMG, else the .LBL beside it) with INCIDENCE_ANGLE and
    SUB_SOLAR_AZIMUTH. PDS defines SUB_SOLAR_AZIMUTH as clockwise from the image's 3 o'clock direction
    (towards the right edge), like NORTH_AZIMUTH, so compass = SUB_SOLAR_AZIMUTH - NORTH_AZIMUTH, with
    NORTH_AZIMUTH = 270 (north up, as on map-projected orthos) when absent; elevation = 90 - incidence.
    """
    path = Path(path)
    side = sidecar_of(path)
    if side.exists() and side != path:
        sun = _json_sun(read_json(side), side)
        if sun is not None:
            return sun
    site_json = path.parent / SITE_JSON
    if path.name == SITE_FILES["ortho"][0] and site_json.exists():
        products = read_json(site_json).get("provenance", {}).get("products", {})
        baked = (products.get("ortho") or {}).get("baked_sun")
        if baked:
            return check_sun((baked["elevation_deg"], baked["azimuth_deg"]), f"{site_json} baked_sun")
    labels = [path] if path.suffix.lower() in (".lbl", ".img") else [path.with_suffix(".LBL"), path.with_suffix(".lbl")]
    for label in labels:
        if label.exists():
            return _label_sun(label)
    return None


def _json_sun(meta, where) -> tuple[float, float] | None:
    sun = meta.get("sun") if isinstance(meta, dict) else None
    if not isinstance(sun, dict) or "elevation_deg" not in sun or "azimuth_deg" not in sun:
        return None
    return check_sun((sun["elevation_deg"], sun["azimuth_deg"]), f"{where} sun")


def _label_sun(label_path: Path) -> tuple[float, float] | None:
    from .hirise import read_pds3_label  # only for HiRISE products

    label = read_pds3_label(label_path)
    inc, ssa, north = (_find_keyword(label, k) for k in ("INCIDENCE_ANGLE", "SUB_SOLAR_AZIMUTH", "NORTH_AZIMUTH"))
    if inc is None or ssa is None:
        return None
    north = 270.0 if north is None else north
    return check_sun((90.0 - inc, ssa - north), f"{label_path} INCIDENCE_ANGLE/SUB_SOLAR_AZIMUTH")


def _find_keyword(obj, key: str) -> float | None:
    """A numeric keyword anywhere in a PDS3 label (HiRISE nests viewing geometry in a GROUP)."""
    v = obj.get(key)
    if isinstance(v, int | float):
        return float(v)
    for child in obj.children:
        found = _find_keyword(child, key)
        if found is not None:
            return found
    return None
