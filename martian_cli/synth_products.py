"""The products a HiRISE stereo pair gives of a synthetic site's truth (what a vehicle has):
  dtm      the truth smoothed to a stereo DTM's effective resolution (Gaussian, FWHM 3 m), sampled at
           1 m/post, plus spatially correlated noise (0.25 m RMS) and a few NaN holes; optionally the
           stereo pair's failures (interpolated shadows and sand, blunders).
  ortho    8-bit grayscale at 0.25 m/px: DN = albedo * ORTHO_DN_PER_ALBEDO; with `bake_sun` the true
           surface's Lambertian shading and cast shadows at acquisition are multiplied in, normalised
           so that flat lit ground keeps its albedo DN (as a stretched HiRISE ortho).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .filters import fill_nearest, gaussian_blur
from .shading import cast_shadows

TRUTH_RES_M = 0.25
DTM_POST_M = 1.0
DTM_EFFECTIVE_RES_M = 3.0  # FWHM of the smoothing a stereo matcher's correlation window amounts to
DTM_SMOOTH_SIGMA_M = DTM_EFFECTIVE_RES_M / (2.0 * math.sqrt(2.0 * math.log(2.0)))
DTM_NOISE_RMS_M = 0.25
DTM_NOISE_CORR_M = 3.0  # Gaussian correlation scale of the stereo noise
ORTHO_DN_PER_ALBEDO = 255.0 / 0.4  # albedo 0.4 saturates; Mars dust is ~0.25

# Stereo DTM failures (`stereo_failures=True`). HiRISE stereo DTMs are interpolated wherever correlation
# fails: in shadows and over smooth, featureless sand (Kirk et al. 2008, JGR 113 E00A24: "areas of
# poor correlation ... were interpolated"; producers flag them in the figure-of-merit map), and a few
# blunders (false correlations: pits and spikes of metres) survive editing. Sizes here are ours.
STEREO_SUN = (35.0, 240.0)  # the stereo pair's sun (elevation, compass azimuth), an afternoon HiRISE pass
FAILURE_MIN_AREA_M2 = 20.0  # shadows or sand smaller than this still correlate (the matcher's window)
BLUNDERS_PER_KM2 = 40.0
BLUNDER_HEIGHT_M = (1.0, 4.0)
BLUNDER_RADIUS_M = (2.0, 6.0)


def smooth_to_dtm(surface: np.ndarray) -> np.ndarray:
    """The noise-free product DTM of a 0.25 m true surface: Gaussian smoothing to the effective
    resolution (FWHM DTM_EFFECTIVE_RES_M), sampled at the 1 m post centres of the same bounds."""
    smooth = gaussian_blur(surface, DTM_SMOOTH_SIGMA_M / TRUTH_RES_M)
    # a 1 m post's centre lies midway between truth pixels 4i+1 and 4i+2 on both axes
    return 0.25 * (smooth[1::4, 1::4] + smooth[2::4, 1::4] + smooth[1::4, 2::4] + smooth[2::4, 2::4])


def _product_dtm(surface, sand, rng_noise, rng_holes):
    """Smoothed truth at 1 m posts, plus correlated noise and a few holes."""
    dtm = smooth_to_dtm(surface)
    m = dtm.shape[0]
    noise = gaussian_blur(rng_noise.standard_normal((m, m), dtype=np.float32), DTM_NOISE_CORR_M / DTM_POST_M)
    dtm = dtm + DTM_NOISE_RMS_M * noise / noise.std()
    # holes: stereo fails on smooth, textureless sand, so most sit there
    sand_dtm = sand[2::4, 2::4]
    count = max(2, int(round(5 * (m * DTM_POST_M / 512.0) ** 2)))
    reach = int(math.ceil(7.0 * 1.45 / DTM_POST_M)) + 1  # largest radius times the largest wobble
    for _ in range(count):
        for _try in range(20):
            r, c = rng_holes.integers(m // 10, m - m // 10, 2)
            if rng_holes.random() < 0.3 + sand_dtm[r, c]:
                break
        radius = rng_holes.uniform(2.0, 7.0) / DTM_POST_M
        r0, c0 = max(0, r - reach), max(0, c - reach)
        rows, cols = np.mgrid[r0:min(m, r + reach + 1), c0:min(m, c + reach + 1)]
        ang = np.arctan2(rows - r, cols - c)
        wobble = 1.0 + 0.3 * np.sin(3 * ang + rng_holes.uniform(0, 6.3)) \
            + 0.15 * np.sin(5 * ang + rng_holes.uniform(0, 6.3))
        patch = dtm[r0:r0 + rows.shape[0], c0:c0 + rows.shape[1]]
        patch[np.hypot(rows - r, cols - c) < radius * wobble] = np.nan
    return dtm.astype(np.float32)


def _stereo_failures(dtm, surface, sand, rng):
    """Where a stereo pair fails to correlate (cast shadows under the pair's sun, broad featureless
    sand), the DTM is interpolated across from the edges; plus a few blunders. Returns the DTM and a
    summary (the share of posts interpolated, the blunder count)."""
    m = dtm.shape[0]
    shadow = cast_shadows(surface, TRUTH_RES_M, *STEREO_SUN)
    bad = (shadow.reshape(m, 4, m, 4).mean(axis=(1, 3)) > 0.5) | (sand[2::4, 2::4] > 0.8)
    bad = ndimage.binary_opening(bad, iterations=1)  # isolated posts still correlate
    labels, count = ndimage.label(bad)
    if count:
        sizes = ndimage.sum(bad, labels, index=np.arange(1, count + 1)) * DTM_POST_M**2
        bad = np.isin(labels, 1 + np.nonzero(sizes >= FAILURE_MIN_AREA_M2)[0])
    out = dtm.copy()
    if bad.any():  # membrane interpolation from the failed area's edges, as a stereo pipeline fills
        filled = np.where(bad | np.isnan(dtm), np.nan, dtm)
        guess = fill_nearest(filled)
        for _ in range(200):
            guess[bad] = gaussian_blur(guess, 2.0)[bad]
        out[bad] = guess[bad]
        out[np.isnan(dtm)] = np.nan
    count = rng.poisson(BLUNDERS_PER_KM2 * (m * DTM_POST_M) ** 2 / 1e6)
    yy, xx = np.mgrid[0:m, 0:m]
    for _ in range(count):
        r, c = rng.uniform(0, m, 2)
        radius = rng.uniform(*BLUNDER_RADIUS_M) / DTM_POST_M
        h = rng.uniform(*BLUNDER_HEIGHT_M) * rng.choice([-1.0, 1.0])
        out += (h * np.exp(-0.5 * ((yy - r) ** 2 + (xx - c) ** 2) / radius**2)).astype(np.float32)
    return out.astype(np.float32), {"interpolated": round(float(bad.mean()), 4), "blunders": int(count)}


def _ortho_dn(albedo, shading):
    v = albedo if shading is None else albedo * shading
    return np.clip(np.round(v * ORTHO_DN_PER_ALBEDO), 0, 255).astype(np.uint8)
