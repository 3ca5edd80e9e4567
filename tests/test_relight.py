"""Relighting a map to another sun from its DTM: identity, gain over the unrelit map, shadows, CLI."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

import martian_cli.relight as relight_mod
import martian_cli.relight_files as relight_files_mod
from martian_cli.errors import UserError
from martian_cli.frames import Grid, MarsCRS
from martian_cli.geotiff import read_geotiff, write_geotiff
from martian_cli.map_sun import map_sun_from_metadata
from martian_cli.relight import relight
from martian_cli.relight_config import NAIVE, STEPS, RelightConfig
from martian_cli.shading import cast_shadows, hillshade, shade
from martian_cli.site import resample_to
from martian_cli.synth import BAKE_SKY, synth_site
from martian_cli.synth_products import ORTHO_DN_PER_ALBEDO
from mbl.cli import app

MAP_SUN = (20.0, 45.0)
TARGET_SUN = (40.0, 225.0)  # higher, from the opposite side: every shading gradient flips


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
def baked_site(tmp_path_factory):
    """A 96 m synthetic site whose ortho carries the map sun's shading; its product DTM is noisy."""
    return synth_site(tmp_path_factory.mktemp("baked") / "site", seed=7, size_m=96.0, bake_sun=MAP_SUN)


@pytest.fixture(scope="module")
def case(baked_site):
    ortho = baked_site.ortho()
    surface = baked_site.read("truth_surface").data
    albedo = baked_site.read("truth_albedo").data
    return {"map": ortho.data, "grid": ortho.grid, "dtm": resample_to(baked_site.dtm(), ortho.grid),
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


# ------------------------------------------------------------------------------ map sun metadata

def test_map_sun_from_render_json_site_json_and_hirise_label(tmp_path, baked_site):
    m = tmp_path / "maps" / "m0.tif"
    m.parent.mkdir()
    m.write_bytes(b"")
    (tmp_path / "maps" / "m0.json").write_text(json.dumps({"sun": {"elevation_deg": 35.0, "azimuth_deg": 275.0}}))
    assert map_sun_from_metadata(m) == (35.0, 275.0)
    assert map_sun_from_metadata(baked_site.path("ortho")) == MAP_SUN

    jp2 = tmp_path / "ESP_000001_1985_RED_A_01_ORTHO.JP2"
    jp2.write_bytes(b"")
    jp2.with_suffix(".LBL").write_text(
        "PDS_VERSION_ID = PDS3\nGROUP = VIEWING_PARAMETERS\n  INCIDENCE_ANGLE = 50.0 <DEG>\n"
        "  SUB_SOLAR_AZIMUTH = 160.0 <DEG>\n  NORTH_AZIMUTH = 270.0 <DEG>\nEND_GROUP = VIEWING_PARAMETERS\nEND\n")
    el, az = map_sun_from_metadata(jp2)
    # clockwise from 3 o'clock with north at 270 (up): 160 deg is 70 deg past south, towards west
    assert el == pytest.approx(40.0) and az == pytest.approx(250.0)

    bare = tmp_path / "bare.tif"
    bare.write_bytes(b"")
    assert map_sun_from_metadata(bare) is None


# ------------------------------------------------------------------------------------------ CLI

@pytest.fixture
def files(tmp_path, baked_site):
    """The site's ortho (no metadata beside it) and DTM copied into a clean folder."""
    ortho, dtm = baked_site.ortho(), baked_site.dtm()
    write_geotiff(tmp_path / "map.tif", ortho.data, ortho.grid)
    write_geotiff(tmp_path / "dtm.tif", dtm.data, dtm.grid)
    return tmp_path


def run(args):
    result = CliRunner().invoke(app, ["relight", *map(str, args)])
    return result.exit_code, result.output


def test_cli_writes_a_georeferenced_relit_map_and_confidence_on_the_map_grid(files):
    rasterio = pytest.importorskip("rasterio")
    out = files / "relit.tif"
    code, text = run([files / "map.tif", "--dtm", files / "dtm.tif", "--map-sun", "20,45",
                      "--query-sun", "40,225", "--out", out])
    assert code == 0, text
    conf_path = files / "relit_confidence.tif"
    with rasterio.open(files / "map.tif") as src, rasterio.open(out) as a, rasterio.open(conf_path) as b:
        for r in (a, b):
            assert (r.width, r.height) == (src.width, src.height)
            assert r.transform.almost_equals(src.transform)
            assert r.crs == src.crs
        assert a.dtypes[0] == "uint8" and b.dtypes[0] == "float32"
        conf = b.read(1)
        assert 0.0 <= conf.min() and conf.max() <= 1.0


def test_cli_takes_the_flight_sun_from_the_clock_at_the_maps_centre(files):
    code, text = run([files / "map.tif", "--dtm", files / "dtm.tif", "--map-sun", "20,45",
                      "--date", "2031-05-10", "--lmst", "15:00", "--out", files / "relit.tif"])
    assert code == 0, text
    assert "LMST 15:00:00" in text and read_geotiff(files / "relit.tif").data.shape == (384, 384)


def test_cli_az_convention_martian_reads_the_papers_azimuths(files):
    compass, martian = files / "compass.tif", files / "martian.tif"
    code, text = run([files / "map.tif", "--dtm", files / "dtm.tif", "--map-sun", "20,30", "--query-sun", "40,200",
                      "--out", compass])
    assert code == 0, text
    # the same suns in the paper's convention, counterclockwise from east: 90 - compass
    code, text = run([files / "map.tif", "--dtm", files / "dtm.tif", "--map-sun", "20,60", "--query-sun", "40,250",
                      "--az-convention", "martian", "--out", martian])
    assert code == 0, text
    assert "from sun EL 20.0 AZ 30.0 to EL 40.0 AZ 200.0 deg" in text  # reported as compass
    assert np.array_equal(read_geotiff(compass).data, read_geotiff(martian).data)


def _shifted_dtm(files, dx=0.0, lon0=None):
    dtm = read_geotiff(files / "dtm.tif")
    g = dtm.grid
    crs = g.crs if lon0 is None else MarsCRS(g.crs.radius_m, g.crs.lat_ts_deg, lon0)
    write_geotiff(files / "other.tif", dtm.data, Grid(g.x0 + dx, g.y0, g.res, g.width, g.height, crs))
    return files / "other.tif"


@pytest.mark.parametrize("case_name, extra, message", [
    ("missing map", ["--map", "nope.tif"], "no such file"),
    ("missing dtm", ["--dtm", "nope.tif"], "no such file"),
    ("dtm in another CRS", ["--dtm", "crs"], "another CRS"),
    ("dtm not covering", ["--dtm", "shifted"], "does not cover the map"),
    ("sun below the horizon", ["--query-sun", "-5,100"], "above the horizon"),
    ("sun past the zenith", ["--query-sun", "95,100"], "the zenith is 90"),
    ("night-time LMST", ["--query-sun", None, "--date", "2031-05-10", "--lmst", "23:00"], "below the horizon"),
    ("no map sun", ["--map-sun", None], "no acquisition sun"),
    ("malformed sun", ["--query-sun", "40"], "comma-separated"),
    ("unknown azimuth convention", ["--az-convention", "east"], "unknown azimuth convention"),
    ("a site position with a given sun", ["--lat", "10"], "with --query-sun they do nothing"),
])
def test_cli_bad_input_exits_2_with_one_line_and_writes_nothing(files, case_name, extra, message):
    args = {"--map": str(files / "map.tif"), "--dtm": str(files / "dtm.tif"), "--map-sun": "20,45",
            "--query-sun": "40,225"}
    pairs = list(zip(extra[::2], extra[1::2], strict=True))
    for key, value in pairs:
        if value == "crs":
            value = str(_shifted_dtm(files, lon0=10.0))
        elif value == "shifted":
            value = str(_shifted_dtm(files, dx=40.0))
        elif value == "nope.tif":
            value = str(files / "nope.tif")
        args[key] = value
    cmd = [args.pop("--map")]
    for key, value in args.items():
        if value is not None:
            cmd += [key, value]
    out = files / "relit.tif"
    code, text = run([*cmd, "--out", out])
    assert code == 2, (case_name, text)
    assert message in text and len(text.strip().splitlines()) == 1, text
    assert "Traceback" not in text
    assert not out.exists() and not (files / "relit_confidence.tif").exists()


# ------------------------------------------------------------------------ outputs vs inputs (issue 14)

@pytest.mark.parametrize("target, confidence", [("map.tif", None), ("dtm.tif", None),
                                                ("relit.tif", "dtm.tif"), ("relit.tif", "map.tif"),
                                                ("map_depth.tif", None), ("map_truth_depth.tif", None)])
def test_cli_refuses_an_output_that_is_an_input_or_its_companion(files, target, confidence):
    """An output on an input, or a map's depth or truth depth (localize reads them as that map's by name) is
    refused in one line, and no file changes."""
    (files / "map.json").write_text(json.dumps({"sun": {"elevation_deg": 20.0, "azimuth_deg": 45.0}}))
    before = {p.name: p.read_bytes() for p in files.iterdir() if p.is_file()}
    extra = [] if confidence is None else ["--confidence", files / confidence]
    out = files / target
    code, text = run([files / "map.tif", "--dtm", files / "dtm.tif", "--map-sun", "20,45", "--query-sun", "40,225",
                      "--out", out, *extra])
    assert code == 2, text
    assert "overwrite" in text and len(text.strip().splitlines()) == 1 and "Traceback" not in text, text
    after = {p.name: p.read_bytes() for p in files.iterdir() if p.is_file()}
    assert after == before


@pytest.mark.parametrize("option, target, message", [
    ("--out", "site/truth/surface.tif", "is the true surface of the site in {tmp}/site/ (site.json); writing there"),
    ("--out", "site/truth/albedo.tif", "is the true albedo of the site in {tmp}/site/ (site.json); writing there"),
    ("--out", "site/ortho.tif", "is the ortho of the site in {tmp}/site/ (site.json); writing there"),
    ("--confidence", "site/truth/surface.tif", "is the true surface of the site in {tmp}/site/"),
    ("--confidence", "r1/queries/obs_000000.png", "give a .tif path for the confidence raster"),
    ("--confidence", "r1/maps/map.json", "give a .tif path for the confidence raster"),
    ("--out", "r1/maps/m1_depth.tif", "is the depth of maps/m1.tif of the render in {tmp}/r1/; writing there")])
def test_cli_refuses_to_overwrite_a_site_s_or_a_render_s_files(tmp_path, baked_site, option, target, message):
    """Found by probing: relighting the map of a render onto a site's truth, ortho or a query (any
    extension for --confidence) replaced it without a word; none of them is this command's input."""
    site = baked_site.folder
    (tmp_path / "site").mkdir()
    for name in ("site.json", "ortho.tif", "dtm.tif", "truth/surface.tif", "truth/albedo.tif"):
        (tmp_path / "site" / name).parent.mkdir(exist_ok=True)
        (tmp_path / "site" / name).write_bytes((site / name).read_bytes())
    (tmp_path / "r1" / "maps").mkdir(parents=True)
    (tmp_path / "r1" / "queries").mkdir()
    for name in ("map", "m1"):  # the map relit, and another of the render's
        (tmp_path / "r1" / "maps" / f"{name}.tif").write_bytes((site / "ortho.tif").read_bytes())
        (tmp_path / "r1" / "maps" / f"{name}_depth.tif").write_bytes((site / "dtm.tif").read_bytes())
        (tmp_path / "r1" / "maps" / f"{name}.json").write_text(json.dumps({"kind": "map", "sun": {
            "elevation_deg": 20.0, "azimuth_deg": 45.0}}))
    (tmp_path / "r1" / "queries" / "obs_000000.png").write_bytes(b"\x89PNG a query")
    (tmp_path / "r1" / "queries" / "obs_000000.json").write_text(json.dumps({"kind": "observation"}))
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    outputs = {"--out": tmp_path / "relit.tif", option: tmp_path / target}  # the case's --out replaces relit.tif
    code, text = run([tmp_path / "r1" / "maps" / "map.tif", "--dtm", tmp_path / "site" / "dtm.tif",
                      "--query-sun", "40,225", *(a for o, p in outputs.items() for a in (o, p))])
    assert code == 2 and len(text.strip().splitlines()) == 1 and "Traceback" not in text, text
    assert f"{option} {tmp_path / target}: " in text and message.format(tmp=tmp_path) in text, text
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("case", ["out is a folder", "folder is a file"])
def test_cli_unwritable_out_fails_before_the_work(files, monkeypatch, case):
    (files / "afile").write_text("x")
    out = files if case == "out is a folder" else files / "afile" / "relit.tif"
    monkeypatch.setattr(relight_files_mod, "relight", lambda *a, **k: pytest.fail("the work started before the check"))
    code, text = run([files / "map.tif", "--dtm", files / "dtm.tif", "--map-sun", "20,45", "--query-sun", "40,225",
                      "--out", out if case != "out is a folder" else files / "sub.tif", *(
                          ["--confidence", files] if case == "out is a folder" else [])])
    assert code == 2, text
    assert len(text.strip().splitlines()) == 1 and "Traceback" not in text, text
    assert not (files / "sub.tif").exists()


def test_cli_refuses_an_8_bit_dtm(files):
    dtm = read_geotiff(files / "dtm.tif")
    write_geotiff(files / "dtm8.tif", np.clip(dtm.data - np.nanmin(dtm.data), 0, 255).astype(np.uint8), dtm.grid)
    code, text = run([files / "map.tif", "--dtm", files / "dtm8.tif", "--map-sun", "20,45", "--query-sun", "40,225",
                      "--out", files / "relit.tif"])
    assert code == 2 and "an 8-bit raster is an image, not an elevation model" in text, text
    assert len(text.strip().splitlines()) == 1 and not (files / "relit.tif").exists()


def test_a_uint16_dtm_no_data_gets_no_confidence(files):
    from martian_cli.geotiff import TAG_GDAL_NODATA, TAG_PIXEL_SCALE, TAG_TIEPOINT, _geokeys

    dtm = read_geotiff(files / "dtm.tif")
    g = dtm.grid
    z = np.round(dtm.data - np.nanmin(dtm.data) + 1000).astype(np.uint16)
    z[:, : g.width // 2] = 0  # no-data on the west half
    d, dbl, asc = _geokeys(g.crs)
    tifffile = pytest.importorskip("tifffile")
    tifffile.imwrite(files / "dtm16.tif", z, extratags=[
        (TAG_PIXEL_SCALE, "d", 3, (g.res, g.res, 0.0), True), (TAG_TIEPOINT, "d", 6, (0, 0, 0, g.x0, g.y0, 0), True),
        (34735, "H", len(d), d, True), (34736, "d", len(dbl), dbl, True), (34737, "s", 0, asc, True),
        (TAG_GDAL_NODATA, "s", 0, "0", True)])
    code, text = run([files / "map.tif", "--dtm", files / "dtm16.tif", "--map-sun", "20,45", "--query-sun",
                      "40,225", "--out", files / "relit.tif"])
    assert code == 0, text
    conf = read_geotiff(files / "relit_confidence.tif").data
    assert conf[:, : conf.shape[1] // 2 - 4].max() == 0.0 and conf[:, conf.shape[1] // 2 + 4:].max() > 0.5


@pytest.mark.parametrize("nodata", [0, 255])
def test_cli_keeps_an_integer_maps_no_data(files, baked_site, nodata):
    """A uint8 map's no-data collar (GDAL's tag) stays no-data, tagged, with confidence 0, and no relit
    pixel reads as no-data; the rest is relit as without the collar (up to the exposure, which is fitted
    over the valid pixels)."""
    rasterio = pytest.importorskip("rasterio")
    ortho = baked_site.ortho()
    assert ortho.data.dtype == np.uint8
    clean = np.clip(ortho.data, 1, 254)  # the value marks the collar alone
    data = clean.copy()
    collar = np.zeros(data.shape, bool)
    collar[: data.shape[0] // 4] = True
    data[collar] = nodata
    write_geotiff(files / "collar.tif", data, ortho.grid, nodata=nodata)
    write_geotiff(files / "clean.tif", clean, ortho.grid)
    sun = ["--map-sun", "20,45", "--query-sun", "40,225"]
    code, text = run([files / "collar.tif", "--dtm", files / "dtm.tif", *sun, "--out", files / "relit.tif"])
    assert code == 0, text
    code, text = run([files / "clean.tif", "--dtm", files / "dtm.tif", *sun, "--out", files / "whole.tif"])
    assert code == 0, text
    with rasterio.open(files / "relit.tif") as a, rasterio.open(files / "relit_confidence.tif") as c, \
            rasterio.open(files / "whole.tif") as w:
        relit, conf, whole = a.read(1), c.read(1), w.read(1)
        assert a.nodata == nodata
    assert (relit[collar] == nodata).all() and (conf[collar] == 0).all()
    assert not (relit[~collar] == nodata).any()
    far = slice(data.shape[0] // 2, None)  # away from the collar, where its fill cannot reach
    assert np.corrcoef(relit[far].ravel(), whole[far].ravel())[0, 1] > 0.95


def test_localize_and_triplets_relight_a_window_with_no_data_as_the_command_does(files, baked_site):
    """`relight_map` is the one reader `localize --relight` and `make-triplets --relight` share with
    `relight`: a window's integer no-data stays out (0, confidence 0) there too."""
    from martian_cli.relight_files import relight_map

    ortho = baked_site.ortho()
    data = np.clip(ortho.data, 1, 254)
    data[:40] = 0
    write_geotiff(files / "collar.tif", data, ortho.grid, nodata=0)
    window = (10, 20, 100, 60)  # rows 20-80: half of it in the collar
    g = ortho.grid.window(*window)
    dtm = resample_to(read_geotiff(files / "dtm.tif", elevation=True), g)
    relit, conf, valid = relight_map(files / "collar.tif", window, dtm, g.res, (20.0, 45.0), (40.0, 225.0),
                                     RelightConfig())
    assert valid is not None and not valid[:20].any() and valid[20:].all()
    assert (relit[:20] == 0).all() and (conf[:20] == 0).all() and (relit[20:] > 0).mean() > 0.9
    plain = relight_map(files / "map.tif", window, dtm, g.res, (20.0, 45.0), (40.0, 225.0), RelightConfig())
    assert plain[2] is None  # no no-data declared: nothing masked
