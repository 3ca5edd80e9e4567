"""`martian_cli.relight`: relighting a map to another sun from its DTM (identity, gain over the unrelit map,
cast shadows, tiles, no-data); the command is tested in test_relight_cli."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from relight_scene import MAP_SUN, TARGET_SUN

import martian_cli.relight as relight_mod
from martian_cli.errors import UserError
from martian_cli.relight import relight
from martian_cli.relight_config import NAIVE, STEPS, RelightConfig
from martian_cli.shading import cast_shadows, hillshade, shade
from martian_cli.site import resample_to
from martian_cli.synth import BAKE_SKY
from martian_cli.synth_products import ORTHO_DN_PER_ALBEDO


def ncc(a, b, mask=None):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    m = np.isfinite(a) & np.isfinite(b) if mask is None else mask
    a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


def low_pass(x, sigma_px=8.0):
    from scipy import ndimage

    return ndimage.gaussian_filter(np.asarray(x, np.float32), sigma_px)


def render_dn(albedo, elev, res, sun):
    s = shade(elev, res, *sun, sky=BAKE_SKY) / (math.sin(math.radians(sun[0])) + BAKE_SKY)
    return np.clip(np.round(albedo * s * ORTHO_DN_PER_ALBEDO), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def case(relight_site):
    ortho = relight_site.ortho()
    surface = relight_site.read("truth_surface").data
    albedo = relight_site.read("truth_albedo").data
    return {"map": ortho.data, "grid": ortho.grid, "dtm": resample_to(relight_site.dtm(), ortho.grid),
            "target": render_dn(albedo, surface, ortho.grid.res, TARGET_SUN)}


# ---------------------------------------------------------------------------------------- maths

@pytest.mark.parametrize("name", ["naive", "default", "lommel_seeliger"])
def test_relighting_to_the_same_sun_is_the_identity(case, name):
    cfg = {"naive": NAIVE, "default": RelightConfig(), "lommel_seeliger": RelightConfig(model="lommel_seeliger")}[name]
    out, conf = relight(case["map"], case["dtm"], 0.25, MAP_SUN, MAP_SUN, cfg)
    assert out.dtype == np.uint8 and out.shape == case["map"].shape
    assert np.abs(out.astype(int) - case["map"]).max() <= 1
    assert conf.dtype == np.float32 and 0.0 <= conf.min() and conf.max() <= 1.0


def test_a_zenith_map_sun_relights_without_error(case):
    """A map lit from overhead has no slope shading to undo (the sun-el benchmark has one at EL 90)."""
    out, conf = relight(case["map"], case["dtm"], 0.25, (90.0, 0.0), TARGET_SUN)
    assert out.shape == case["map"].shape and np.isfinite(conf).all()
    assert out.std() > 0


def test_relighting_towards_the_target_sun_correlates_with_the_truth_target(case):
    unrelit = ncc(case["map"], case["target"])
    naive = ncc(relight(case["map"], case["dtm"], 0.25, MAP_SUN, TARGET_SUN, NAIVE)[0], case["target"])
    out, conf = relight(case["map"], case["dtm"], 0.25, MAP_SUN, TARGET_SUN)
    robust = ncc(out, case["target"])
    assert unrelit < 0.0  # an opposite sun inverts the shading: the unrelit map anti-correlates
    assert robust > unrelit + 0.4
    assert robust > naive + 0.1
    # at the scales the DTM resolves, relighting from it explains most of the change
    assert ncc(low_pass(out), low_pass(case["target"])) > 0.6
    assert (conf > 0.5).mean() > 0.8


def test_every_step_runs_and_improves_on_the_unrelit_map(case):
    unrelit = ncc(low_pass(case["map"]), low_pass(case["target"]))
    for name, cfg in STEPS.items():
        out, _ = relight(case["map"], case["dtm"], 0.25, MAP_SUN, TARGET_SUN, cfg)
        assert ncc(low_pass(out), low_pass(case["target"])) > unrelit + 0.5, name


def test_a_map_rendered_from_its_dtm_relights_like_a_direct_render():
    """The issue's check: where the render surface is the DTM, relit ~ direct render (> 0.95 where lit)."""
    rng = np.random.default_rng(0)
    n, res = 256, 0.25
    from scipy import ndimage

    z = ndimage.gaussian_filter(rng.standard_normal((n, n)), 12.0).astype(np.float32) * 60.0  # slopes ~20 deg
    albedo = (0.2 + 0.05 * ndimage.gaussian_filter(rng.standard_normal((n, n)), 2.0)).astype(np.float32)
    sun_a, sun_b = (30.0, 300.0), (45.0, 120.0)
    source, target = render_dn(albedo, z, res, sun_a), render_dn(albedo, z, res, sun_b)
    lit = np.ones(z.shape, bool)
    for sun in (sun_a, sun_b):
        lit &= (hillshade(z, res, *sun) > 0) & ~cast_shadows(z, res, *sun)
    assert ncc(source, target, lit) < 0.5
    assert ncc(relight(source, z, res, sun_a, sun_b, NAIVE)[0], target, lit) > 0.95
    assert ncc(relight(source, z, res, sun_a, sun_b)[0], target, lit) > 0.9


@pytest.mark.parametrize("az", [90.0, 180.0, 300.0])
def test_target_cast_shadows_are_dark_and_point_away_from_the_sun_with_the_right_length(az):
    """A 6 m x 6 m x 5 m block on flat ground, mapped under a near-zenith sun, relit to a 30 deg sun.

    The DTM here is exact, so it is not smoothed: smoothing a 5 m step by 0.5 m lowers its shoulder and
    shortens the shadow by about a metre (the price of smoothing a noisy product DTM).
    """
    n, res, height, el = 200, 0.25, 5.0, 30.0
    z = np.zeros((n, n), np.float32)
    c, half = n // 2, 12
    z[c - half:c + half, c - half:c + half] = height
    source = render_dn(np.full((n, n), 0.25, np.float32), z, res, (85.0, 0.0))  # almost no shadow here
    out, conf = relight(source, z, res, (85.0, 0.0), (el, az), replace(RelightConfig(), dtm_sigma_m=0.0))
    ground = float(np.median(out[:20, :20]))
    # walk from the block's centre away from the sun, and towards it
    away = np.array([-math.sin(math.radians(az)), math.cos(math.radians(az))])  # (col, row) step
    t = np.arange(0.0, 60.0, 0.5)

    def profile(direction):
        cols = np.round(c + direction[0] * t).astype(int)
        rows = np.round(c + direction[1] * t).astype(int)
        return out[rows, cols].astype(np.float32), conf[rows, cols]

    shade_side, shade_conf = profile(away)
    sun_side, sun_conf = profile(-away)
    edge = half / max(abs(away[0]), abs(away[1]))  # px from the centre to the block's edge along the walk
    length = height / math.tan(math.radians(el)) / res  # 34.6 px beyond the edge
    inside = (t > edge + 2) & (t < edge + 0.7 * length)
    assert shade_side[inside].max() < 0.4 * ground
    assert sun_side[t > edge + 4].min() > 0.8 * ground  # nothing dark on the sun's side (past the wall)
    lit_again = t[(t > edge) & (shade_side > 0.5 * ground)].min() - edge
    assert abs(lit_again - length) * res < 1.0  # shadow length h / tan(el) within a metre
    assert shade_conf[inside].mean() < sun_conf[t > edge + 2].mean()  # the DTM's shadows are less sure


def test_relight_has_no_preferred_direction(case):
    """Mirroring the map and its DTM east-west and both suns with them mirrors the relit map: no step moves
    anything towards one side (the map-shadow mask once moved a pixel south-east, which cost relighting
    from the south-west a third of its band-pass agreement on the benchmark maps)."""
    crop = (slice(0, 256), slice(0, 256))
    img, dtm = case["map"][crop], case["dtm"][crop]
    mirror_sun = lambda sun: (sun[0], (360.0 - sun[1]) % 360.0)  # noqa: E731
    a = relight(img, dtm, 0.25, MAP_SUN, TARGET_SUN)[0].astype(np.float32)
    b = relight(np.fliplr(img).copy(), np.fliplr(dtm).copy(), 0.25, mirror_sun(MAP_SUN), mirror_sun(TARGET_SUN))[0]
    b = np.fliplr(b).astype(np.float32)
    inner = (slice(16, -16), slice(16, -16))  # the spectral step's tiles are not mirror images at the edges
    assert ncc(a[inner], b[inner]) > 0.995
    assert np.abs(a[inner] - b[inner]).mean() < 0.02 * a[inner].mean()


@pytest.mark.parametrize("az, d_col, d_row", [(90.0, -2, 0), (0.0, 0, 2), (270.0, 2, 0), (180.0, 0, -2)])
def test_the_map_shadow_mask_moves_away_from_the_sun(az, d_col, d_row):
    """Shadows fall away from the sun: a sun in the east (90) moves the mask west (-x), one in the north
    (0, the image's top) moves it down."""
    from martian_cli.relight_map_side import shift_away_from_sun

    mask = np.zeros((12, 12), np.float32)
    mask[5, 5] = 1.0
    moved = shift_away_from_sun(mask, az, 2.0)
    assert moved[5 + d_row, 5 + d_col] == pytest.approx(1.0, abs=1e-3)


def test_the_map_shadow_mask_stays_in_place():
    from martian_cli.relight_map_side import drop_specks

    dark = np.zeros((12, 12), np.float32)
    dark[4:8, 3:6] = 1.0  # a shadow
    dark[1, 9] = 1.0  # a speck
    want = dark.copy()
    want[1, 9] = 0.0
    np.testing.assert_array_equal(drop_specks(dark), want)


def test_dtm_holes_get_no_confidence(case):
    dtm = case["dtm"].copy()
    dtm[100:140, 100:140] = np.nan
    out, conf = relight(case["map"], dtm, 0.25, MAP_SUN, TARGET_SUN)
    assert conf[110:130, 110:130].max() == 0.0
    assert out[110:130, 110:130].min() >= 0 and np.isfinite(out.astype(np.float32)).all()


def test_tiles_leave_no_seams(case, monkeypatch):
    img = case["map"].astype(np.float32)
    whole, _ = relight(img, case["dtm"], 0.25, MAP_SUN, TARGET_SUN)
    monkeypatch.setattr(relight_mod, "TILE", 100)
    tiled, _ = relight(img, case["dtm"], 0.25, MAP_SUN, TARGET_SUN)
    rel = np.abs(tiled - whole) / np.mean(whole)
    # the spectral step works per tile, so the two differ by about 1 DN in 200 everywhere (without it they
    # are identical); a seam would show as more difference along the tiles' edges than between them
    assert np.percentile(rel, 99) < 0.025 and rel.mean() < 0.0065
    by_row, by_col = rel.mean(axis=1), rel.mean(axis=0)
    for profile in (by_row, by_col):
        edges = [k for k in range(len(profile)) if k % 100 in (99, 0)]
        assert profile[edges].mean() < 1.25 * np.delete(profile, edges).mean()


def test_float_maps_keep_nan_and_exposure(case):
    img = case["map"].astype(np.float32)
    img[:10, :10] = np.nan
    out, conf = relight(img, case["dtm"], 0.25, MAP_SUN, TARGET_SUN)
    assert out.dtype == np.float32 and np.isnan(out[:10, :10]).all() and (conf[:10, :10] == 0).all()
    assert np.nanmean(out) == pytest.approx(np.nanmean(img), rel=1e-3)


def test_no_data_in_a_float_map_leaves_the_rest_relit_as_without_it(case):
    """Found by probing: a NaN patch of 1.5% entered the fits as black and spoiled the whole map (NCC 0.24)."""
    img = case["map"].astype(np.float32)
    whole, _ = relight(img, case["dtm"], 0.25, MAP_SUN, TARGET_SUN)
    holed = img.copy()
    holed[10:30, 10:60] = np.nan
    out, _ = relight(holed, case["dtm"], 0.25, MAP_SUN, TARGET_SUN)
    away = np.zeros(img.shape, bool)
    away[80:, :] = True  # clear of the patch and the relight's reach
    assert ncc(out, whole, away) > 0.999  # 0.985 before the fix on this small site
    assert np.isnan(out[10:30, 10:60]).all()


@pytest.mark.parametrize("change, message", [
    ({"map_sun": (0.0, 10.0)}, "above the horizon"),
    ({"target_sun": (95.0, 10.0)}, "the zenith is 90"),
    ({"target_sun": (30.0,)}, "two numbers"),
    ({"dtm_on_map_grid": np.zeros((4, 4), np.float32)}, "not on the map's grid"),
    ({"dtm_on_map_grid": "all NaN"}, "no valid elevation"),
    ({"config": RelightConfig(model="hapke")}, "unknown shading model"),
])
def test_bad_input_raises_one_line_user_errors(case, change, message):
    args = {"map_img": case["map"], "dtm_on_map_grid": case["dtm"], "res_m": 0.25, "map_sun": MAP_SUN,
            "target_sun": TARGET_SUN, **change}
    if isinstance(args["dtm_on_map_grid"], str):
        args["dtm_on_map_grid"] = np.full(case["map"].shape, np.nan, np.float32)
    with pytest.raises(UserError, match=message) as err:
        relight(**args)
    assert "\n" not in str(err.value)
