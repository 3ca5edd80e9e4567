"""The relight's DTM side, on a coarse work grid (`RelightConfig.work_res_m`): the fields computed from
the DTM (log shading ratio with the target's cast shadows, confidence from DTM holes and slope
uncertainty, map shading, local albedo of lit ground), and the block means and bilinear upsampling
between the map's grid and the work grid."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .filters import gaussian_blur, normalized_blur
from .relight_config import RelightConfig
from .shading import cast_shadows, hillshade

STRIP_ROWS = 512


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
