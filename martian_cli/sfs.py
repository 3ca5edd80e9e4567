"""Shape from shading: refine a product DTM from the map's own shading (docs/sfs.md).

A stereo DTM resolves about 3 m; the map was shaded by the true surface under a known sun, so its
pixels hold the relief the DTM misses. The solver (after Alexandrov and Beyer 2018, NASA Ames Stereo
Pipeline's `sfs`; our own formulation) finds the height field z on the map's grid, a log-albedo field
and one exposure per map that minimise, summed over every map k of the site (photometric stereo when
there are several):

    photometric  Cauchy(log I_k - [e_k + a + log(R_k(z) + sky)]) / sigma_p   over pixels lit in map k
    tie          soft-L1((G * z - dtm) / tie_error_m)   over valid DTM posts: the DTM is the truth seen
                 through the stereo matcher's smoothing G (Gaussian, `tie_smoothing_m`), so z keeps the
                 DTM's low frequencies and is free above them
    smoothness   second differences of z (slope change per pixel), and gradients of the albedo field

R_k is `martian_cli.shading.reflectance` (Lambert or Lommel-Seeliger), the same law relight uses; the
sky term is relight's. The albedo lives on a coarse grid (`albedo_res_m`): fine brightness is shape's
to explain, broad brightness albedo's. Cast shadows (too dark for the local albedo, or shadowed by the
DTM), saturated and no-data pixels carry no direct-sun signal and are masked; DTM holes carry no tie.
The robust losses keep albedo edges (tracks, patches) and DTM blunders from becoming spikes.

Solved coarse to fine (`levels`, each twice the resolution of the one before) with torch autograd and
L-BFGS on the CPU, in tiles with a padding that are blended with linear ramps across their overlap
(martian_cli.sfs_files runs the tiles from files, resumable, sharded).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np
from scipy import ndimage

from .errors import UserError
from .filters import fill_nearest, gaussian_blur, normalized_blur
from .frames import sun_direction
from .shading import MODELS, cast_shadows, reflectance, slopes

DN_NODATA = 0  # integer maps: 0 is no data (imported HiRISE products), the top DN is saturated


@dataclass(frozen=True)
class SfsConfig:
    """The solver's terms and schedule; the defaults were tuned on the synthetic benchmark sites."""

    model: str = "lambert"  # reflectance law (martian_cli.shading.MODELS)
    pixel_model: str = "area"  # how a pixel samples the surface: "area" or "central" (_pixel_reflectance)
    sky: float = 0.05  # sky light relative to a sun facing the surface (as relight and shading.shade)
    photometric_sigma: float = 0.05  # scale of the Cauchy loss on log brightness (5% brightness)
    tie_error_m: float = 0.25  # the DTM's height error, m: scale of the tie's soft-L1 loss
    tie_smoothing_m: float = 1.27  # Gaussian sigma of the stereo DTM's smoothing, m (3 m FWHM)
    tie_weight: float = 0.02  # weight of the tie per pixel (its errors are correlated over metres)
    hole_tie: float = 0.2  # in DTM holes, the tie to the interpolated start at this share of the weight,
    # so that slopes integrated across a hole (and its shadows) cannot wander off
    smooth_weight: float = 2.0  # weight of the squared slope change per pixel
    albedo_res_m: float = 2.0  # the albedo field's grid, m: brightness finer than this is shape's
    albedo_smooth_weight: float = 1.0  # weight of the albedo field's squared gradient per cell
    shadow_sigma_m: float = 3.0  # scale of the local albedo level the shadow test compares with, m
    levels: int = 3  # multi-scale: the finest level is the map's resolution, each coarser one x2
    iterations: int = 20  # L-BFGS iterations per level (40 buys little: docs/sfs.md)
    tile_px: int = 512  # tile core at the map's resolution (memory and time scale with it)
    pad_m: float = 8.0  # tile padding each side, m: blended with the neighbours' across 2 x pad

    def validate(self) -> None:
        if self.pixel_model not in ("area", "central"):
            raise UserError(f"unknown pixel model {self.pixel_model!r}; choose area or central")
        if self.model not in MODELS:
            raise UserError(f"unknown shading model {self.model!r}; choose one of {', '.join(MODELS)}")
        if not 0.0 < self.sky < 1.0:
            raise UserError(f"--sky {self.sky}: the sky term must lie strictly between 0 and 1 (shadows need some "
                            "light, and the sun some share)")
        for name in ("photometric_sigma", "tie_error_m", "tie_smoothing_m", "tie_weight", "albedo_res_m",
                     "shadow_sigma_m", "pad_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise UserError(f"sfs {name} = {v} must be a number > 0")
        for name in ("smooth_weight", "albedo_smooth_weight", "hole_tie"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise UserError(f"sfs {name} = {v} must be a number >= 0")
        if not 1 <= self.levels <= 6:
            raise UserError(f"sfs levels {self.levels}: 1 to 6 resolution levels")
        if self.iterations < 1:
            raise UserError(f"--iterations {self.iterations}: at least 1 L-BFGS iteration per level")
        if self.tile_px < 64:
            raise UserError(f"--tile-px {self.tile_px}: tiles of at least 64 map pixels")


@dataclass
class TileResult:
    """One solved tile: refined elevation (NaN without support), albedo, confidence 0..1."""

    elevation: np.ndarray
    albedo: np.ndarray
    confidence: np.ndarray


# ------------------------------------------------------------------------------------ preparation

def as_brightness(img: np.ndarray) -> np.ndarray:
    """A map as float32 brightness, NaN where it holds no signal (no data, saturated)."""
    a = np.asarray(img)
    if a.dtype.kind in "ui":
        top = np.iinfo(a.dtype).max
        out = a.astype(np.float32)
        out[(a == DN_NODATA) | (a == top)] = np.nan
        return out
    out = a.astype(np.float32)
    out[~(out > 0)] = np.nan  # zero, negative and NaN carry no log brightness
    return out


def _fill_holes(z: np.ndarray) -> np.ndarray:
    """NaN filled smoothly from the nearest valid heights (a start for the solver, tied to nothing)."""
    bad = ~np.isfinite(z)
    if not bad.any():
        return z
    filled = fill_nearest(z)
    return np.where(bad, gaussian_blur(filled, 4.0), filled).astype(np.float32)


def lit_masks(images, suns, z0: np.ndarray, res: float, cfg: SfsConfig) -> list[np.ndarray]:
    """Per map, True where the pixel is lit by the sun and has signal.

    A shadowed pixel sees only the sky, so it is darker than lit ground of its local albedo would be by
    about sky / (R + sky); the test splits the two in log space. Shadows the DTM casts are added, and
    the mask is eroded by a pixel (penumbra, the edge pixels are mixed).
    """
    masks = []
    for img, sun in zip(images, suns, strict=True):
        s = reflectance(*slopes(z0, res), sun_direction(*sun), cfg.model) + cfg.sky
        valid = np.isfinite(img)
        q = np.where(valid, img / s, np.nan)  # albedo x exposure where lit
        level = np.nanmedian(q) if valid.any() else 1.0
        w = (valid & (q > 0.5 * level)).astype(np.float32)
        sigma = cfg.shadow_sigma_m / res
        local, density = normalized_blur(np.nan_to_num(q), w, sigma)
        local = np.where(density > 1e-3, local, level)
        dark = img < local * np.sqrt(cfg.sky * s)
        lit = valid & ~dark & ~cast_shadows(z0, res, *sun)
        masks.append(ndimage.binary_erosion(lit, iterations=1, border_value=1))
    return masks


# --------------------------------------------------------------------------------------- solver

def _torch():
    import torch

    return torch


def _gauss_kernel(sigma_px: float):
    torch = _torch()
    r = max(1, int(math.ceil(3.0 * sigma_px)))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma_px) ** 2)
    return k / k.sum()


def _conv_gauss(z, kernel):
    """Separable Gaussian of a (H, W) tensor, edges replicated."""
    torch = _torch()
    F = torch.nn.functional
    r = (kernel.numel() - 1) // 2
    t = F.pad(z[None, None], (r, r, r, r), mode="replicate")
    t = F.conv2d(t, kernel.view(1, 1, 1, -1))
    t = F.conv2d(t, kernel.view(1, 1, -1, 1))
    return t[0, 0]


def _pixel_reflectance(z, res: float, sun, cfg: SfsConfig):
    """Reflectance of the interior pixels (H-2, W-2) of a height tensor (or array).

    "area": a pixel sees the four surface cells between its centre's neighbours (each with the slope of
    its 2x2 corners) and averages their light, as a renderer's or a camera's pixel integrates its area
    (it fits our Cycles renders clearly better than central differences: log correlation 0.968 vs 0.935
    on a bench map at EL 10). "central": the central-difference slopes of `shading.slopes`.
    """
    if cfg.pixel_model == "central":
        gx = (z[1:-1, 2:] - z[1:-1, :-2]) / (2.0 * res)
        gy = (z[:-2, 1:-1] - z[2:, 1:-1]) / (2.0 * res)  # rows go south
        return reflectance(gx, gy, sun, cfg.model)
    dx, dy = z[:, 1:] - z[:, :-1], z[:-1, :] - z[1:, :]  # east and north differences
    cells = reflectance(0.5 * (dx[:-1] + dx[1:]) / res, 0.5 * (dy[:, :-1] + dy[:, 1:]) / res, sun, cfg.model)
    return 0.25 * (cells[:-1, :-1] + cells[:-1, 1:] + cells[1:, :-1] + cells[1:, 1:])


def _down(a: np.ndarray, f: int, how: str = "mean") -> np.ndarray:
    """f x f block reduction (the edge blocks padded by replication); NaN-aware mean, or all() of a mask."""
    if f == 1:
        return a
    h, w = a.shape
    hp, wp = -(-h // f) * f, -(-w // f) * f
    b = np.pad(a, ((0, hp - h), (0, wp - w)), mode="edge").reshape(hp // f, f, wp // f, f)
    if how == "all":
        return b.all(axis=(1, 3))
    return _nanmean(b, (1, 3))


def _nanmean(a: np.ndarray, axis) -> np.ndarray:
    """Mean of the finite values (NaN where there are none), float32, without numpy's empty-slice warning."""
    ok = np.isfinite(a)
    n = ok.sum(axis=axis)
    return np.where(n > 0, np.where(ok, a, 0.0).sum(axis=axis) / np.maximum(n, 1), np.nan).astype(np.float32)


def _up(t, shape):
    """Bilinear resize of a (h, w) tensor to `shape`."""
    torch = _torch()
    return torch.nn.functional.interpolate(t[None, None], size=shape, mode="bilinear", align_corners=False)[0, 0]


def solve_tile(images, suns, dtm: np.ndarray, res: float, cfg: SfsConfig = SfsConfig()) -> TileResult:
    """Refine `dtm` (float32 m on the images' grid, NaN holes) from maps `images` lit by `suns`.

    images: 2-D arrays on one grid (`as_brightness` applies: integer 0 / top DN and non-positive floats
    carry no signal); suns: (elevation, compass azimuth) degrees per image; res: metres per pixel.
    """
    torch = _torch()
    imgs = [as_brightness(i) for i in images]
    dtm = np.asarray(dtm, dtype=np.float32)
    h, w = dtm.shape
    has_dtm = np.isfinite(dtm)
    if not has_dtm.any():
        raise UserError("the DTM has no valid elevation over this area")
    base = float(np.nanmean(dtm))  # solve relative heights: float32 keeps sub-millimetre detail
    z0 = _fill_holes(dtm - np.float32(base))
    lit = lit_masks(imgs, suns, z0, res, cfg)
    logs = [np.log(np.where(m, i, 1.0)).astype(np.float32) for i, m in zip(imgs, lit, strict=True)]

    # start: albedo x exposure from the DTM's shading, exposures relative to the first map
    starts = []
    for L, m, sun in zip(logs, lit, suns, strict=True):
        s = np.log(reflectance(*slopes(z0, res), sun_direction(*sun), cfg.model) + cfg.sky)
        starts.append(np.where(m, L - s, np.nan))
    any_lit = np.any(lit, axis=0)
    e0 = [0.0] + [float(np.nanmedian(a - starts[0])) if np.isfinite(a - starts[0]).any() else 0.0
                  for a in starts[1:]]
    a0 = _nanmean(np.stack([a - e for a, e in zip(starts, e0, strict=True)]), 0)
    fa = max(1, int(round(cfg.albedo_res_m / res)))
    a0 = _down(np.where(any_lit, a0, np.nan), fa)
    a0 = _fill_holes(np.where(np.isfinite(a0), a0, np.nan)) if np.isfinite(a0).any() else np.zeros_like(a0)

    albedo = torch.tensor(a0, requires_grad=True)
    exposure = torch.tensor(e0[1:], dtype=torch.float32, requires_grad=True)
    suns_v = [tuple(float(v) for v in sun_direction(*s)) for s in suns]
    dz = None
    for level in range(cfg.levels - 1, -1, -1):
        f = 2 ** level
        r_l = res * f
        zl = _down(z0, f)
        if level and min(zl.shape) < 16:
            continue  # too coarse for this tile: start at a finer level
        shape = zl.shape
        dz = torch.zeros(shape) if dz is None else _up(dz.detach(), shape)
        dz.requires_grad_(True)
        terms = _level_terms(logs, lit, has_dtm, zl, f, r_l, cfg)
        _minimise([dz, albedo, exposure], partial(_cost, dz, albedo, exposure, terms, suns_v, r_l, cfg, shape),
                  cfg.iterations)

    with torch.no_grad():
        z = torch.tensor(z0) + dz
        zn = z.numpy().astype(np.float32)
        alb_full = _up(albedo, (h, w)).numpy()
        fit, albedo_px = _fit_and_albedo(zn, logs, lit, alb_full, [0.0] + exposure.tolist(), suns_v, res, cfg)
    support = (np.sum(fit, axis=0) / len(imgs))
    confidence = gaussian_blur(support * np.where(has_dtm, 1.0, 0.5), 1.0).astype(np.float32)
    # no support: neither the DTM nor a lit pixel of any map (a map's no-data or saturated pixels over
    # valid DTM keep the DTM's heights, smoothly joined)
    no_support = ~has_dtm & ~any_lit
    elevation = np.where(no_support, np.nan, zn + np.float32(base)).astype(np.float32)
    confidence[no_support] = 0.0
    albedo_px[~np.any([np.isfinite(i) for i in imgs], axis=0)] = np.nan
    return TileResult(elevation, albedo_px.astype(np.float32), confidence)


@dataclass
class _Terms:
    """One level's data as tensors: the start heights, log images and lit weights (interior pixels),
    the tie's target (the DTM, holes interpolated) and weight, the tie's kernel."""

    z0: object
    logs: list
    weights: list
    dtm: object
    tie_weight: object
    kernel: object
    n_lit: float


def _level_terms(logs, lit, has_dtm, zl, f, r_l, cfg) -> _Terms:
    torch = _torch()
    # a coarse pixel is lit when all its fine pixels are; its log brightness is their mean
    ws = [torch.tensor(_down(m, f, "all")[1:-1, 1:-1].astype(np.float32)) for m in lit]
    ls = [torch.tensor(np.nan_to_num(_down(np.where(m, L, np.nan), f)[1:-1, 1:-1])) for L, m in zip(logs, lit, strict=True)]
    # the tie's target is the start itself: the DTM, and in its holes the interpolation (weaker)
    weight = np.where(_down(has_dtm.astype(np.float32), f) > 0.5, 1.0, cfg.hole_tie).astype(np.float32)
    return _Terms(torch.tensor(zl), ls, ws, torch.tensor(zl), torch.tensor(weight),
                  _gauss_kernel(cfg.tie_smoothing_m / r_l), max(1.0, float(sum(float(w.sum()) for w in ws))))


def _exposures(exposure):
    """The first map's exposure is 1 (log 0): the albedo field carries the common scale."""
    torch = _torch()
    return [torch.zeros(())] + list(exposure.unbind())


def _cost(dz, albedo, exposure, t: _Terms, suns_v, r_l, cfg: SfsConfig, shape):
    torch = _torch()
    z = t.z0 + dz
    a = _up(albedo, shape)[1:-1, 1:-1]
    photo = 0.0
    for L, w, sun, e in zip(t.logs, t.weights, suns_v, _exposures(exposure), strict=True):
        r = (L - (e + a + torch.log(_pixel_reflectance(z, r_l, sun, cfg) + cfg.sky))) / cfg.photometric_sigma
        photo = photo + (w * torch.log1p(r * r)).sum()
    tie_r = (_conv_gauss(z, t.kernel) - t.dtm) / cfg.tie_error_m
    tie = (t.tie_weight * (torch.sqrt(1.0 + tie_r * tie_r) - 1.0)).mean()
    d2x = (z[:, 2:] - 2.0 * z[:, 1:-1] + z[:, :-2]) / r_l  # slope change per pixel
    d2y = (z[2:, :] - 2.0 * z[1:-1, :] + z[:-2, :]) / r_l
    smooth = (d2x * d2x).mean() + (d2y * d2y).mean()
    asmooth = 0.0
    if min(albedo.shape) > 1:
        agx, agy = albedo[:, 1:] - albedo[:, :-1], albedo[1:, :] - albedo[:-1, :]
        asmooth = (agx * agx).mean() + (agy * agy).mean()
    return photo / t.n_lit + cfg.tie_weight * tie + cfg.smooth_weight * smooth + cfg.albedo_smooth_weight * asmooth


def _minimise(params, cost, iterations: int) -> None:
    torch = _torch()
    params = [p for p in params if p.numel()]
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, history_size=10, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-9, tolerance_change=1e-12)

    def closure():
        opt.zero_grad()
        c = cost()
        c.backward()
        return c

    opt.step(closure)


def _fit_and_albedo(z, logs, lit, albedo_field, exposures, suns_v, res, cfg: SfsConfig):
    """Per map, how well the refined surface explains each lit pixel (0..1), and the albedo: the
    brightness with the shading taken out, averaged over the maps that see the pixel lit (else the
    solver's smooth albedo field)."""
    fits, num, den = [], np.zeros(z.shape, np.float32), np.zeros(z.shape, np.float32)
    for L, m, sun, e in zip(logs, lit, suns_v, exposures, strict=True):
        R = np.pad(_pixel_reflectance(z, res, sun, cfg), 1, mode="edge")  # numpy runs it as torch does
        a_px = L - e - np.log(R + cfg.sky)
        r = (a_px - albedo_field) / cfg.photometric_sigma
        fit = np.where(m, np.exp(-0.5 * (r / 3.0) ** 2), 0.0)  # within a few sigma: explained
        fits.append(fit.astype(np.float32))
        num += np.where(m, a_px, 0.0)
        den += m
    log_albedo = np.where(den > 0, num / np.maximum(den, 1), albedo_field)
    return fits, np.exp(log_albedo)
