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

Configuration: `martian_cli.relight_config`; the DTM side: `relight_dtm_side`; the map side (shadows,
high frequencies): `relight_map_side`; on GeoTIFF files: `relight_files`.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import UserError
from .filters import fill_nearest, gaussian_blur
from .frames import sun_angle_deg
from .relight_config import HF_REACH, RelightConfig
from .relight_dtm_side import _block_mean, _dtm_fields, _upsample
from .relight_map_side import _hf_filter_params, _hf_relight, _shadow_threshold, _unshadow
from .sun import check_sun

TILE = 1024  # map-side tiles (plus a halo) bound the memory of the fine-grid steps
# Bumped whenever the same inputs and settings relight to other pixels, so caches of relit areas
# (mbl.cache.relit_key) are not served from an older algorithm. 2: map shadows no longer moved a pixel.
# 3: a float map's no-data is filled before the fits (integer maps relight as in 2). 4: an integer map's
# GDAL no-data value is kept out of the fits too.
ALGORITHM_VERSION = 4


def relight(map_img: np.ndarray, dtm_on_map_grid: np.ndarray, res_m: float, map_sun, target_sun,
            config: RelightConfig = RelightConfig(), valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Relight `map_img` (lit by `map_sun`) to `target_sun` with the DTM on the same grid.

    map_img: 2-D grayscale (uint8/uint16 DN or float; NaN = no data; `valid`: False where an integer
    map's no-data value stands, which comes back 0 with confidence 0); dtm_on_map_grid: float32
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
    dtype = img.dtype
    valid = (np.isfinite(img) if img.dtype.kind == "f" else np.ones(img.shape, bool)) & \
        (True if valid is None else np.asarray(valid, bool))
    if not valid.any():
        raise UserError("the map has no valid pixels")
    if not valid.all():  # no-data filled from its neighbours (as DTM holes are), so it enters no fit or filter
        img = fill_nearest(np.where(valid, img.astype(np.float32), np.float32(np.nan)))
    cfg = config
    is_int = dtype.kind in "ui"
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
    keep = math.exp(-(sun_angle_deg(map_sun, target_sun) / cfg.shadow_keep_deg) ** 2)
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
            L_unshadowed, shadow = _unshadow(L, fields, rows, cols, thr, cfg, res_m, map_sun[1])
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
        scale = float(np.sum(img[valid], dtype=np.float64)) / max(float(np.sum(relit[valid], dtype=np.float64)), 1e-12)
        relit *= np.float32(scale)
    if is_int:
        return np.clip(np.round(np.nan_to_num(relit)), 0, np.iinfo(dtype).max).astype(dtype), confidence
    return relit.astype(np.float32), confidence


def _sample_tiles(h: int, w: int, size: int) -> list[tuple[int, int]]:
    """Up to 4 tile origins spread over the map, for the global spectral fit."""
    rs = sorted({max(0, min(h - size, int(h * q - size / 2))) for q in (0.3, 0.7)})
    cs = sorted({max(0, min(w - size, int(w * q - size / 2))) for q in (0.3, 0.7)})
    return [(r, c) for r in rs for c in cs]
