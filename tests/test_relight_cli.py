"""`mars-mbl relight` and `martian_cli.relight_files`: the map's sun from its metadata, a georeferenced relit
map and confidence on the map's grid, the flight's sun from the clock, bad input, outputs that would
overwrite inputs or a site's or render's files, integer no-data, and localize / triplets relighting a
window as the command does."""

from __future__ import annotations

import json

import numpy as np
import pytest
from relight_scene import MAP_SUN
from typer.testing import CliRunner

import martian_cli.relight_files as relight_files_mod
from martian_cli.frames import Grid, MarsCRS
from martian_cli.geotiff import read_geotiff, write_geotiff
from martian_cli.map_sun import map_sun_from_metadata
from martian_cli.relight_config import RelightConfig
from martian_cli.site import resample_to
from mbl.cli import app

# ------------------------------------------------------------------------------ map sun metadata

def test_map_sun_from_render_json_site_json_and_hirise_label(tmp_path, relight_site):
    m = tmp_path / "maps" / "m0.tif"
    m.parent.mkdir()
    m.write_bytes(b"")
    (tmp_path / "maps" / "m0.json").write_text(json.dumps({"sun": {"elevation_deg": 35.0, "azimuth_deg": 275.0}}))
    assert map_sun_from_metadata(m) == (35.0, 275.0)
    assert map_sun_from_metadata(relight_site.path("ortho")) == MAP_SUN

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
def files(tmp_path, relight_site):
    """The site's ortho (no metadata beside it) and DTM copied into a clean folder."""
    ortho, dtm = relight_site.ortho(), relight_site.dtm()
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
def test_cli_refuses_to_overwrite_a_site_s_or_a_render_s_files(tmp_path, relight_site, option, target, message):
    """Found by probing: relighting the map of a render onto a site's truth, ortho or a query (any
    extension for --confidence) replaced it without a word; none of them is this command's input."""
    site = relight_site.folder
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
def test_cli_keeps_an_integer_maps_no_data(files, relight_site, nodata):
    """A uint8 map's no-data collar (GDAL's tag) stays no-data, tagged, with confidence 0, and no relit
    pixel reads as no-data; the rest is relit as without the collar (up to the exposure, which is fitted
    over the valid pixels)."""
    rasterio = pytest.importorskip("rasterio")
    ortho = relight_site.ortho()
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


def test_localize_and_triplets_relight_a_window_with_no_data_as_the_command_does(files, relight_site):
    """`relight_map` is the one reader `localize --relight` and `make-triplets --relight` share with
    `relight`: a window's integer no-data stays out (0, confidence 0) there too."""
    from martian_cli.relight_files import relight_map

    ortho = relight_site.ortho()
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
