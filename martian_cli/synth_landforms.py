"""The truth of a synthetic site (simulation and evaluation only), 0.25 m/px:
  surface  float32 metres: fractal relief, craters (power-law sizes, fresh and degraded, rims and
           ejecta), boulders (0.5-3 m), a ripple field (metre-scale, sub-metre high).
  albedo   float32 0..1 (normal albedo): dust (bright), bedrock (mid), dark sand (dunes, crater
           floors, lows), rocks, fine texture.
Everything is vectorised (FFT noise, per-crater patches, batched rock stamps); each component takes
its own random generator (`martian_cli.synth.synth_site` draws them from one seed).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import fft, ndimage

from .filters import gaussian_blur
from .frames import Grid

# Normal albedos of the units (Mars: bright dust ~0.25-0.3, bedrock between, dark basaltic sand ~0.1-0.15)
ALBEDO_DUST, ALBEDO_BEDROCK, ALBEDO_SAND, ALBEDO_ROCK = 0.27, 0.21, 0.14, 0.18

CRATER_D_RANGE_M = (2.0, 100.0)
CRATER_SFD_SLOPE = 1.8  # cumulative N(>D) ~ D^-slope
CRATER_DENSITY_PER_M2 = 2.8e-3  # N(>2 m)
ROCK_D_RANGE_M = (0.5, 3.0)
ROCK_SFD_SLOPE = 2.5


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
