"""A procedural Mars site: a true surface and albedo, and the products a HiRISE stereo pair gives.

`synth_site` makes one and writes its site folder: the truth's landforms come from
`martian_cli.synth_landforms`, the DTM and ortho from `martian_cli.synth_products`. Deterministic for
a seed: each component draws from its own child of one SeedSequence.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass

import numpy as np

from .errors import UserError
from .frames import MARS_RADIUS_M, Grid, MarsCRS
from .geotiff import Raster
from .shading import shade
from .site_folder import Site, check_out_folder, write_site
from .synth_landforms import (
    CRATER_D_RANGE_M,
    CRATER_SFD_SLOPE,
    ROCK_D_RANGE_M,
    ROCK_SFD_SLOPE,
    _albedo,
    _bedrock_mask,
    _crater_catalogue,
    _crater_rows,
    _relief,
    _ripples,
    _rock_catalogue,
    _sand_mask,
    _stamp_craters,
    _stamp_rocks,
)
from .synth_products import (
    BLUNDER_HEIGHT_M,
    DTM_EFFECTIVE_RES_M,
    DTM_NOISE_CORR_M,
    DTM_NOISE_RMS_M,
    DTM_POST_M,
    DTM_SMOOTH_SIGMA_M,
    ORTHO_DN_PER_ALBEDO,
    STEREO_SUN,
    TRUTH_RES_M,
    _ortho_dn,
    _product_dtm,
    _stereo_failures,
)

BAKE_SKY = 0.05
BASE_ELEVATION_M = -2550.0  # about the Jezero crater floor on the MOLA areoid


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
    recipe = {  # what makes the site: rerunning the same command may rewrite it, another may not
        "generator": "martian_cli.synth.synth_site",
        "seed": seed,
        "parameters": {"size_m": size_m, "bake_sun": list(bake_sun) if bake_sun else None,
                       "center_lat": center_lat, "center_lon": center_lon, "style": asdict(style),
                       "stereo_failures": stereo_failures},
    }
    check_out_folder(out_dir, recipe)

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
        **recipe,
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
