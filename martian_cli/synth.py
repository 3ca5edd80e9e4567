"""A procedural Mars site: a true surface and albedo, and the products a HiRISE stereo pair gives.

Truth (simulation and evaluation only), 0.25 m/px:
  surface  float32 metres: fractal relief, craters (power-law sizes, fresh and degraded, rims and
           ejecta), boulders (0.5-3 m), a ripple field (metre-scale, sub-metre high).
  albedo   float32 0..1 (normal albedo): dust (bright), bedrock (mid), dark sand (dunes, crater
           floors, lows), rocks, fine texture.
Products (what a vehicle has):
  dtm      the truth smoothed to a stereo DTM's effective resolution (Gaussian, FWHM 3 m), sampled at
           1 m/post, plus spatially correlated noise (0.25 m RMS) and a few NaN holes.
  ortho    8-bit grayscale at 0.25 m/px: DN = albedo * ORTHO_DN_PER_ALBEDO; with `bake_sun` the true
           surface's Lambertian shading and cast shadows at acquisition are multiplied in, normalised
           so that flat lit ground keeps its albedo DN (as a stretched HiRISE ortho).
Everything is vectorised (FFT noise, per-crater patches, batched rock stamps) and deterministic for
a seed: each component draws from its own child of one SeedSequence.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass

import cv2
import numpy as np
from scipy import fft, ndimage

from .errors import UserError
from .filters import fill_nearest, gaussian_blur
from .frames import MARS_RADIUS_M, Grid, MarsCRS
from .geotiff import Raster
from .shading import cast_shadows, shade
from .site_folder import Site, write_site

TRUTH_RES_M = 0.25
DTM_POST_M = 1.0
DTM_EFFECTIVE_RES_M = 3.0  # FWHM of the smoothing a stereo matcher's correlation window amounts to
DTM_SMOOTH_SIGMA_M = DTM_EFFECTIVE_RES_M / (2.0 * math.sqrt(2.0 * math.log(2.0)))
DTM_NOISE_RMS_M = 0.25
DTM_NOISE_CORR_M = 3.0  # Gaussian correlation scale of the stereo noise
ORTHO_DN_PER_ALBEDO = 255.0 / 0.4  # albedo 0.4 saturates; Mars dust is ~0.25
BAKE_SKY = 0.05
BASE_ELEVATION_M = -2550.0  # about the Jezero crater floor on the MOLA areoid

# Normal albedos of the units (Mars: bright dust ~0.25-0.3, bedrock between, dark basaltic sand ~0.1-0.15)
ALBEDO_DUST, ALBEDO_BEDROCK, ALBEDO_SAND, ALBEDO_ROCK = 0.27, 0.21, 0.14, 0.18

CRATER_D_RANGE_M = (2.0, 100.0)
CRATER_SFD_SLOPE = 1.8  # cumulative N(>D) ~ D^-slope
CRATER_DENSITY_PER_M2 = 2.8e-3  # N(>2 m)
ROCK_D_RANGE_M = (0.5, 3.0)
ROCK_SFD_SLOPE = 2.5

# Stereo DTM failures (`stereo_failures=True`). HiRISE stereo DTMs are interpolated wherever correlation
# fails: in shadows and over smooth, featureless sand (Kirk et al. 2008, JGR 113 E00A24: "areas of
# poor correlation ... were interpolated"; producers flag them in the figure-of-merit map), and a few
# blunders (false correlations: pits and spikes of metres) survive editing. Sizes here are ours.
STEREO_SUN = (35.0, 240.0)  # the stereo pair's sun (elevation, compass azimuth), an afternoon HiRISE pass
FAILURE_MIN_AREA_M2 = 20.0  # shadows or sand smaller than this still correlate (the matcher's window)
BLUNDERS_PER_KM2 = 40.0
BLUNDER_HEIGHT_M = (1.0, 4.0)
BLUNDER_RADIUS_M = (2.0, 6.0)


@dataclass(frozen=True)
class SiteStyle:
    """The site's make-up as multipliers of the default site's (1 = default), so training sites can
    differ in what the ground is made of."""

    craters: float = 1.0  # crater density
    rocks: float = 1.0  # rock density (background and boulder fields)
    sand: float = 1.0  # dune-field cover, about proportional (the field's threshold moves)
    relief: float = 1.0  # amplitude of the swells and bedrock ridges

    def check(self) -> None:
        for k, v in asdict(self).items():
            if not (math.isfinite(v) and 0.0 <= v <= 10.0):
                raise UserError(f"site style {k}={v}: a multiplier in [0, 10] (1 = the default site)")


def synth_site(out_dir: str | os.PathLike, seed: int = 0, size_m: float = 512.0,
               bake_sun: tuple[float, float] | None = None, center_lat: float = 18.4,
               center_lon: float = 77.45, name: str | None = None, style: SiteStyle = SiteStyle(),
               stereo_failures: bool = False) -> Site:
    """Generate a synthetic site folder (truth + products) and return it.

    The site is centred on (center_lat, center_lon) of a Mars equirectangular CRS with its standard
    parallel at center_lat; `bake_sun` = (elevation, compass azimuth) in degrees bakes acquisition
    shading into the ortho.
    """
    size_m = float(size_m)
    if not (math.isfinite(size_m) and 32.0 <= size_m <= 2048.0 and size_m == round(size_m)):
        raise UserError(f"site size {size_m} m must be a whole number of metres between 32 and 2048")
    if not -80.0 <= center_lat <= 80.0:
        raise UserError(f"centre latitude {center_lat} must be within [-80, 80] deg")
    if bake_sun is not None:
        el, az = (float(v) for v in bake_sun)
        if not 0.0 < el <= 90.0:
            raise UserError(f"--bake-sun elevation {el} deg must be above the horizon (0 < el <= 90)")
        bake_sun = (el, az % 360.0)
    seed = int(seed)
    if seed < 0:
        raise UserError(f"seed {seed} must be a non-negative integer")
    name = name or f"synth-seed{seed}-{int(size_m)}m"

    crs = MarsCRS(MARS_RADIUS_M, center_lat, center_lon)
    x0 = -0.5 * size_m
    y0 = MARS_RADIUS_M * math.radians(center_lat) + 0.5 * size_m
    n = int(round(size_m / TRUTH_RES_M))
    truth_grid = Grid(x0, y0, TRUTH_RES_M, n, n, crs)
    dtm_grid = Grid(x0, y0, DTM_POST_M, n // 4, n // 4, crs)

    streams = np.random.SeedSequence(seed).spawn(9)  # a stream added later keeps the others
    rng = {k: np.random.default_rng(s) for k, s in zip(
        ("relief", "craters", "sand", "ripples", "rocks", "albedo", "noise", "holes", "failures"), streams,
        strict=True)}

    res = TRUTH_RES_M
    bedrock = _bedrock_mask(rng["relief"], n, res)
    relief, fractures = _relief(rng["relief"], n, res, bedrock, style.relief)
    craters = _crater_catalogue(rng["craters"], size_m, style.craters)
    crater_z, floor, halo, wall, bowl = _stamp_craters(n, res, craters)
    fractures *= 1.0 - bowl  # a crater excavates (or its fill buries) the joints it cuts
    ground = relief + crater_z - 0.15 * fractures
    sand = _sand_mask(rng["sand"], n, res, ground, floor, style.sand)
    ripple_z, crest = _ripples(rng["ripples"], n, res, sand)
    rocks = _rock_catalogue(rng["rocks"], n, res, size_m, craters, sand, style.rocks)
    rock_z = _stamp_rocks(n, res, rocks)
    surface = (ground + ripple_z + rock_z + BASE_ELEVATION_M).astype(np.float32)
    albedo = _albedo(rng["albedo"], n, res, ground, bedrock, fractures, sand, crest, halo, wall, rock_z)

    dtm = _product_dtm(surface, sand, rng["noise"], rng["holes"])
    failed = None
    if stereo_failures:
        dtm, failed = _stereo_failures(dtm, surface, sand, rng["failures"])
    shading = None
    if bake_sun is not None:
        shading = shade(surface, res, bake_sun[0], bake_sun[1], sky=BAKE_SKY)
        shading /= math.sin(math.radians(bake_sun[0])) + BAKE_SKY
    ortho = _ortho_dn(albedo, shading)

    crater_rows = _crater_rows(craters, truth_grid)
    provenance = {
        "generator": "martian_cli.synth.synth_site",
        "seed": seed,
        "parameters": {"size_m": size_m, "bake_sun": list(bake_sun) if bake_sun else None,
                       "center_lat": center_lat, "center_lon": center_lon, "style": asdict(style),
                       "stereo_failures": stereo_failures},
        "truth": {"res_m": TRUTH_RES_M, "base_elevation_m": BASE_ELEVATION_M,
                  "albedo": "float32 normal albedo 0..1",
                  "crater_sfd": {"d_range_m": list(CRATER_D_RANGE_M), "cumulative_slope": CRATER_SFD_SLOPE},
                  "rock_sfd": {"d_range_m": list(ROCK_D_RANGE_M), "cumulative_slope": ROCK_SFD_SLOPE},
                  "n_craters_on_site": len(crater_rows), "n_rocks": len(rocks["d"])},
        "products": {
            "dtm": {"post_m": DTM_POST_M, "effective_resolution_m": DTM_EFFECTIVE_RES_M,
                    "smoothing_sigma_m": DTM_SMOOTH_SIGMA_M, "noise_rms_m": DTM_NOISE_RMS_M,
                    "noise_correlation_m": DTM_NOISE_CORR_M,
                    "nodata_fraction": float(np.isnan(dtm).mean()),
                    "stereo_failures": None if failed is None else {
                        "stereo_sun": list(STEREO_SUN), "interpolated_fraction": failed["interpolated"],
                        "blunders": failed["blunders"], "blunder_height_m": list(BLUNDER_HEIGHT_M),
                        "source": "Kirk et al. 2008 (JGR 113 E00A24): interpolated where correlation fails"}},
            "ortho": {"res_m": TRUTH_RES_M, "dn_per_albedo": ORTHO_DN_PER_ALBEDO,
                      "baked_sun": ({"elevation_deg": bake_sun[0], "azimuth_deg": bake_sun[1],
                                     "azimuth_convention": "compass, clockwise from north",
                                     "model": "lambert + cast shadows", "sky": BAKE_SKY,
                                     "normalised_by": "sin(elevation) + sky"} if bake_sun else None)},
        },
    }
    extra = {"truth_craters": {"columns": ["x_m", "y_m", "diameter_m", "degradation"],
                               "rows": crater_rows}}
    layers = {"dtm": Raster(dtm, dtm_grid), "ortho": Raster(ortho, truth_grid),
              "truth_surface": Raster(surface, truth_grid), "truth_albedo": Raster(albedo, truth_grid)}
    return write_site(out_dir, name, center_lat, center_lon, layers, provenance, extra)


# ------------------------------------------------------------------------------------- noise

def _spectral_noise(rng: np.random.Generator, n: int, res: float, beta: float, outer_m: float,
                    inner_m: float | None = None, coarse: int = 1) -> np.ndarray:
    """Periodic Gaussian noise with power ~ f^-beta, flattened beyond `outer_m` and cut below
    `inner_m` (wavelengths); unit standard deviation, float32, n x n.

    Drawn directly as random Fourier coefficients (one inverse FFT). A field without detail finer
    than `coarse` pixels is made on a grid that much coarser and upsampled (bicubic), which is cheap.
    """
    m, r = n // coarse, res * coarse
    fy = fft.fftfreq(m, d=r).astype(np.float32)[:, None]
    fx = fft.rfftfreq(m, d=r).astype(np.float32)[None, :]
    f2 = fx * fx + fy * fy
    amp = (f2 + np.float32(1.0 / outer_m**2)) ** np.float32(-beta / 4.0)
    if inner_m is not None:
        amp *= np.exp(-f2 * np.float32(inner_m**2))
    amp[0, 0] = 0.0
    coef = rng.standard_normal((2, *amp.shape), dtype=np.float32)
    out = fft.irfft2((coef[0] + 1j * coef[1]) * amp, s=(m, m)).astype(np.float32)
    out /= out.std()
    if coarse > 1:
        out = cv2.resize(out, (n, n), interpolation=cv2.INTER_CUBIC)
    return out


def _smooth_noise(rng: np.random.Generator, n: int, res: float, scale_m: float, ragged: bool = False) -> np.ndarray:
    """Smooth blobs of size ~scale_m, or with `ragged` fractal outlines down to 2 m; unit std."""
    if ragged:
        return _spectral_noise(rng, n, res, beta=3.2, outer_m=scale_m, inner_m=8 * res, coarse=4)
    return _spectral_noise(rng, n, res, beta=4.0, outer_m=scale_m, inner_m=scale_m / 4, coarse=4)


def _blur_m(a: np.ndarray, res: float, sigma_m: float) -> np.ndarray:
    """Gaussian blur of a large scale: on a 4x coarser grid, then upsampled."""
    h, w = a.shape
    coarse = cv2.resize(a.astype(np.float32, copy=False), (w // 4, h // 4), interpolation=cv2.INTER_AREA)
    return cv2.resize(gaussian_blur(coarse, sigma_m / (4 * res)), (w, h), interpolation=cv2.INTER_LINEAR)


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    """0 below e0, 1 above e1, a smooth cubic between (float32, in as few passes as possible)."""
    t = np.array(x, dtype=np.float32)  # a copy, then in place
    t -= np.float32(e0)
    t *= np.float32(1.0 / (e1 - e0))
    np.clip(t, 0.0, 1.0, out=t)
    out = np.float32(3.0) - np.float32(2.0) * t
    out *= t
    out *= t
    return out


# ------------------------------------------------------------------------------------ relief

def _bedrock_mask(rng, n, res):
    """Where bedrock is exposed (0..1): patches that relief, fractures and albedo all share."""
    return _smoothstep(0.4, 1.0, _smooth_noise(rng, n, res, 60.0, ragged=True))


def _relief(rng, n, res, bedrock, scale=1.0):
    """Smooth multi-scale swells of a few metres, metre-scale hummocks, and on bedrock low ridges;
    also the polygonal fracture network of the bedrock (0..1), which the caller cuts as grooves."""
    base = 2.0 * _spectral_noise(rng, n, res, beta=4.0, outer_m=250.0)
    hummocks = 0.05 * _spectral_noise(rng, n, res, beta=3.5, outer_m=15.0, inner_m=0.5)
    ridges = 0.6 * (1.0 - np.abs(_spectral_noise(rng, n, res, beta=3.6, outer_m=40.0))) ** 3
    fractures = _joints(rng, n, res, bedrock > 0.01) * bedrock
    outcrop = gaussian_blur(bedrock, 1.0 / res)  # outcrops end in slopes, not walls
    relief = scale * base + hummocks + outcrop * (scale * ridges + 0.12)
    return relief.astype(np.float32), fractures


def _joints(rng, n, res, where, cell_m=4.0, width_m=0.4):
    """A polygonal fracture net (0..1 on the cracks, computed only `where`): edges of Voronoi cells
    of jittered seeds, slightly warped; each pixel looks at the seeds of its 3x3 neighbouring cells."""
    m = int(math.ceil(n * res / cell_m)) + 2
    seed_y = ((np.arange(m)[:, None] + rng.random((m, m))) * cell_m).astype(np.float32).ravel()
    seed_x = ((np.arange(m)[None, :] + rng.random((m, m))) * cell_m).astype(np.float32).ravel()
    rows, cols = np.nonzero(where)
    wy = (rows + 0.5) * res + 0.6 * _smooth_noise(rng, n, res, 8.0)[rows, cols]
    wx = (cols + 0.5) * res + 0.6 * _smooth_noise(rng, n, res, 8.0)[rows, cols]
    ci = np.clip((wy / cell_m).astype(int), 1, m - 2)
    cj = np.clip((wx / cell_m).astype(int), 1, m - 2)
    d1 = np.full(len(rows), np.inf, np.float32)
    d2 = np.full(len(rows), np.inf, np.float32)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            k = (ci + di) * m + (cj + dj)
            d = np.hypot(wy - seed_y[k], wx - seed_x[k])
            d2 = np.minimum(d2, np.maximum(d1, d))
            d1 = np.minimum(d1, d)
    out = np.zeros((n, n), np.float32)
    out[rows, cols] = 1.0 - _smoothstep(0.0, width_m, d2 - d1)
    return out


# ----------------------------------------------------------------------------------- craters

def _powerlaw(rng, count, lo, hi, slope):
    """Sizes with cumulative N(>D) ~ D^-slope, truncated to [lo, hi]."""
    u = rng.random(count)
    return lo * (1.0 - u * (1.0 - (hi / lo) ** -slope)) ** (-1.0 / slope)


def _crater_catalogue(rng, size_m, density=1.0):
    lo, hi = CRATER_D_RANGE_M
    margin = 0.5 * hi  # craters centred outside still reach in
    span = size_m + 2 * margin
    count = rng.poisson(density * CRATER_DENSITY_PER_M2 * span * span)
    d = _powerlaw(rng, count, lo, hi, CRATER_SFD_SLOPE)
    x = rng.uniform(-margin, size_m + margin, count)  # metres east of the west edge
    y = rng.uniform(-margin, size_m + margin, count)  # metres south of the north edge
    # degradation 0 (fresh) .. 1 (nearly erased): age over an erosion time that grows with size,
    # so at one age small craters are softer and many of them are almost gone
    degradation = np.clip(rng.random(count) * 1.2 * (10.0 / d) ** 0.5, 0.0, 1.0)
    return {"x": x, "y": y, "d": d, "s": degradation}


def _crater_profile(s: float):
    """Radial height / D against r / R (0..4) for degradation s: parabolic bowl, rim, r^-3 ejecta."""
    r = np.linspace(0.0, 4.0, 801)
    depth = 0.20 * (1.0 - s) + 0.04 * s  # depth/diameter: fresh simple craters ~0.2
    rim = 0.04 * (1.0 - s) ** 1.5 + 0.004  # rim height/diameter
    z = np.where(r < 1.0, -depth + (depth + rim) * r**2, rim * np.maximum(r, 1.0) ** -3.0)
    z = z * (1.0 - _smoothstep(2.5, 4.0, r))
    sigma = (0.04 + 0.45 * s) / (r[1] - r[0])  # erosion rounds the rim and infills the bowl
    return r, ndimage.gaussian_filter1d(z, sigma, mode="mirror")


def _stamp_craters(n, res, cat):
    """Heights, plus weights 0..1: sandy floors (degraded), dark ejecta halos and bedrock walls
    (fresh), and every crater's bowl."""
    z = np.zeros((n, n), np.float32)
    floor, halo, wall, bowl = (np.zeros((n, n), np.float32) for _ in range(4))
    for x, y, d, s in zip(cat["x"], cat["y"], cat["d"], cat["s"], strict=True):
        radius = 0.5 * d
        reach = 4.0 * radius
        c0, c1 = max(0, int((x - reach) / res)), min(n, int((x + reach) / res) + 1)
        r0, r1 = max(0, int((y - reach) / res)), min(n, int((y + reach) / res) + 1)
        if c0 >= c1 or r0 >= r1:
            continue
        cols = (np.arange(c0, c1, dtype=np.float32) + 0.5) * res - x
        rows = (np.arange(r0, r1, dtype=np.float32) + 0.5) * res - y
        rr = np.hypot(cols[None, :], rows[:, None]) / radius
        table_r, table_z = _crater_profile(s)
        z[r0:r1, c0:c1] += d * np.interp(rr, table_r, table_z).astype(np.float32)
        np.maximum(bowl[r0:r1, c0:c1], 1.0 - _smoothstep(0.85, 1.05, rr), out=bowl[r0:r1, c0:c1])
        if d >= 6.0:  # sand gathers in the floors of old craters
            w = (1.0 - _smoothstep(0.35, 0.8, rr)) * _smoothstep(0.3, 0.7, s)
            np.maximum(floor[r0:r1, c0:c1], w, out=floor[r0:r1, c0:c1])
        if s < 0.35 and d >= 8.0:  # fresh: excavated darker material, bedrock in the walls
            fresh = 1.0 - s / 0.35
            np.maximum(halo[r0:r1, c0:c1], fresh * (1.0 - _smoothstep(1.0, 2.6, rr)), out=halo[r0:r1, c0:c1])
            w = fresh * _smoothstep(0.4, 0.8, rr) * (1.0 - _smoothstep(0.95, 1.15, rr))
            np.maximum(wall[r0:r1, c0:c1], w, out=wall[r0:r1, c0:c1])
    return z, floor, halo, wall, bowl


def _crater_rows(cat, grid: Grid):
    """Catalogue in world metres (only craters whose centre lies on the site), rounded to cm."""
    x = grid.x0 + cat["x"]
    y = grid.y0 - cat["y"]
    xmin, ymin, xmax, ymax = grid.bounds
    keep = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
    return [[round(float(a), 2), round(float(b), 2), round(float(c), 2), round(float(s), 3)]
            for a, b, c, s in zip(x[keep], y[keep], cat["d"][keep], cat["s"][keep], strict=True)]


# ------------------------------------------------------------------------------ sand, ripples

def _sand_mask(rng, n, res, ground, floor, cover=1.0):
    """Where dark sand lies: a dune field, the floors of old craters and topographic lows, 0..1.
    `cover` scales the dune field's share: its threshold on unit noise moves by 0.5 per doubling."""
    shift = 0.5 * math.log2(cover) if cover > 0 else -np.inf
    field = _smoothstep(0.9 - shift, 1.4 - shift, _smooth_noise(rng, n, res, 180.0, ragged=True))
    lows = _smoothstep(0.8, 2.0, _blur_m(ground, res, 12.0) - ground)
    patchy = _smoothstep(0.0, 1.0, _smooth_noise(rng, n, res, 25.0))
    return np.maximum(np.maximum(field, floor), lows * patchy).astype(np.float32)


def _ripples(rng, n, res, sand):
    """Transverse ripples: sharp crests every 3-6 m, up to ~0.5 m high, sinuous and segmented.
    Returns heights and the crest profile 0..1 (bright crests in the albedo)."""
    trend = rng.uniform(0.0, np.pi)
    wavelength = rng.uniform(3.5, 5.0)
    coord = (np.arange(n, dtype=np.float32) + 0.5) * res
    along = np.cos(trend) * coord[None, :] + np.sin(trend) * coord[:, None]
    warp = 1.2 * _smooth_noise(rng, n, res, 80.0) + 0.12 * _smooth_noise(rng, n, res, 15.0)
    phase = 2.0 * np.pi * along / wavelength + 2.0 * np.pi * warp
    crest = ((0.5 + 0.5 * np.cos(phase)) ** 2.5).astype(np.float32)
    segments = _smoothstep(-1.2, 0.4, _smooth_noise(rng, n, res, 12.0))  # crests end and bifurcate
    amplitude = 0.5 * sand * segments * (0.75 + 0.25 * _smooth_noise(rng, n, res, 30.0))
    return (np.maximum(amplitude, 0.0) * crest).astype(np.float32), crest * sand * segments


# ------------------------------------------------------------------------------------- rocks

def _rock_catalogue(rng, n, res, size_m, craters, sand, density=1.0):
    """Rocks: a sparse background, dense boulder fields and blocky ejecta of fresh craters; sand
    buries them."""
    lo, hi = ROCK_D_RANGE_M
    area = size_m * size_m
    fields = _smoothstep(0.6, 1.6, _smooth_noise(rng, n, res, 70.0))
    xs, ys, dmax = [], [], []
    # background + fields: candidates at the field density, thinned by the local density
    dense, sparse = 0.12 * density, 0.004 * density
    m = rng.poisson(dense * area)
    x, y = rng.uniform(0, size_m, m), rng.uniform(0, size_m, m)
    idx_r, idx_c = (y / res).astype(int), (x / res).astype(int)
    keep = rng.random(m) < (sparse + (dense - sparse) * fields[idx_r, idx_c]) / dense
    xs.append(x[keep])
    ys.append(y[keep])
    dmax.append(np.full(keep.sum(), hi))
    # ejecta: blocks around fresh craters, thinning out away from the rim, larger for larger craters
    for cx, cy, d, s in zip(craters["x"], craters["y"], craters["d"], craters["s"], strict=True):
        if s > 0.3 or d < 8.0:
            continue
        k = rng.poisson(density * 0.25 * d * d * (1.0 - s / 0.3))
        r = 0.5 * d * (0.85 + rng.pareto(2.0, k) * 0.6)
        a = rng.uniform(0, 2 * np.pi, k)
        xs.append(cx + r * np.cos(a))
        ys.append(cy + r * np.sin(a))
        dmax.append(np.full(k, min(hi, max(lo * 1.2, 0.06 * d))))
    x, y, dmax = np.concatenate(xs), np.concatenate(ys), np.concatenate(dmax)
    inside = (x >= 0) & (x < size_m) & (y >= 0) & (y < size_m)
    x, y, dmax = x[inside], y[inside], dmax[inside]
    k = len(x)
    d = _powerlaw(rng, k, lo, dmax, ROCK_SFD_SLOPE)
    buried = rng.random(k) < sand[(y / res).astype(int), (x / res).astype(int)]
    k_keep = ~buried
    k = int(k_keep.sum())
    return {"x": x[k_keep], "y": y[k_keep], "d": d[k_keep],
            "h": d[k_keep] * rng.uniform(0.3, 0.55, k), "elong": rng.uniform(0.6, 1.0, k),
            "angle": rng.uniform(0, np.pi, k)}


def _stamp_rocks(n, res, rocks):
    """Rocks as elliptical domes on the ground (heights above it; overlaps take the higher)."""
    out = np.zeros(n * n, np.float32)
    half = int(math.ceil(0.5 * ROCK_D_RANGE_M[1] / res)) + 1
    off = np.arange(-half, half + 1)
    for start in range(0, len(rocks["x"]), 4096):  # batches bound the memory
        sl = slice(start, start + 4096)
        x, y = rocks["x"][sl], rocks["y"][sl]
        c, r = np.floor(x / res).astype(int), np.floor(y / res).astype(int)
        cc = c[:, None, None] + off[None, None, :]
        rr = r[:, None, None] + off[None, :, None]
        dx = (cc + 0.5) * res - x[:, None, None]
        dy = (rr + 0.5) * res - y[:, None, None]
        ca, sa = np.cos(rocks["angle"][sl])[:, None, None], np.sin(rocks["angle"][sl])[:, None, None]
        a = 0.5 * rocks["d"][sl][:, None, None]
        b = a * rocks["elong"][sl][:, None, None]
        rho2 = ((dx * ca + dy * sa) / a) ** 2 + ((-dx * sa + dy * ca) / b) ** 2
        h = rocks["h"][sl][:, None, None] * np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0)) ** 0.8
        ok = (cc >= 0) & (cc < n) & (rr >= 0) & (rr < n) & (h > 0)
        np.maximum.at(out, (rr * n + cc)[ok], h[ok].astype(np.float32))
    return out.reshape(n, n)


# ------------------------------------------------------------------------------------ albedo

def _albedo(rng, n, res, ground, bedrock, fractures, sand, crest, halo, wall, rock_z):
    """Units (dust, bedrock, sand), joints, ripple crests, crater halos, rocks, fine texture, 0..1."""
    gy, gx = np.gradient(_blur_m(ground, res, 2.0), res)
    steep = _smoothstep(0.25, 0.5, np.hypot(gx, gy))  # steep ground sheds its dust
    exposed = np.maximum(np.maximum(bedrock, wall), steep)
    a = ALBEDO_DUST + (ALBEDO_BEDROCK - ALBEDO_DUST) * exposed
    a *= 1.0 - 0.2 * fractures  # joints hold dark sand
    a = a * (1.0 - sand) + (ALBEDO_SAND + 0.04 * crest) * sand
    a *= 1.0 - 0.18 * halo
    rock = _smoothstep(0.02, 0.12, rock_z)
    grain = _spectral_noise(rng, n, res, beta=0.5, outer_m=1.0)  # sub-metre speckle
    a = a * (1.0 - rock) + ALBEDO_ROCK * (1.0 + 0.15 * grain) * rock
    texture = 1.0 + 0.06 * _spectral_noise(rng, n, res, beta=2.0, outer_m=30.0) + 0.03 * grain
    return np.clip(a * texture, 0.02, 0.6).astype(np.float32)


# ---------------------------------------------------------------------------------- products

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
