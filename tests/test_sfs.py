"""Shape from shading (martian_cli.sfs, sfs_files, `mars-mbl sfs`) on a small synthetic site.

The map is rendered here from the site's true surface and albedo with shading's own law (Lambert,
cast shadows, sky), so the truth is known; the solver starts from the site's product DTM.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage
from typer.testing import CliRunner

from martian_cli.frames import Grid, MarsCRS
from martian_cli.geotiff import read_geotiff, read_grid, write_geotiff
from martian_cli.sfs import SfsConfig, _fill_holes, solve_tile
from martian_cli.sfs_files import refine
from martian_cli.shading import cast_shadows, hillshade, shade
from martian_cli.site import resample_to
from martian_cli.synth import synth_site
from martian_cli.synth_products import DTM_SMOOTH_SIGMA_M
from mbl.cli import app

RES = 0.25
# the maps here are shaded by `shading.shade`, i.e. from central-difference slopes: the matched pixel
# model (the default "area" one fits renderers' and cameras' pixels; the command's test runs it)
FAST = SfsConfig(iterations=15, pixel_model="central")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A 64 m site: truth 256 x 256 at 0.25 m, product DTM 64 x 64 at 1 m (resampled to 0.25 m here)."""
    folder = tmp_path_factory.mktemp("sfs_site")
    s = synth_site(folder, seed=11, size_m=64.0)
    truth = read_geotiff(folder / "truth" / "surface.tif")
    albedo = read_geotiff(folder / "truth" / "albedo.tif").data
    dtm = resample_to(read_geotiff(folder / "dtm.tif", elevation=True), truth.grid)
    return {"folder": folder, "site": s, "truth": truth.data, "grid": truth.grid, "albedo": albedo, "dtm": dtm}


def render(truth, albedo, sun):
    """8-bit map of the truth under `sun` (flat lit dust near DN 150 at any elevation)."""
    s = shade(truth, RES, *sun, sky=0.05) / (np.sin(np.radians(sun[0])) + 0.05)
    return np.clip(np.round(albedo * s * 550.0), 1, 254).astype(np.uint8)


def write_map(folder, name, img, grid, sun=None, site_name="sfs-test"):
    path = folder / f"{name}.tif"
    write_geotiff(path, img, grid)
    meta = {"site": site_name}
    if sun is not None:
        meta["sun"] = {"elevation_deg": sun[0], "azimuth_deg": sun[1]}
    (folder / f"{name}.json").write_text(json.dumps(meta))
    return path


def sub3m(z):
    """The relief below the DTM's effective resolution (3 m FWHM): z minus its stereo smoothing."""
    z = np.where(np.isfinite(z), z, np.nanmean(z))
    return z - ndimage.gaussian_filter(z, DTM_SMOOTH_SIGMA_M / RES)


def recovered(z, truth, inner):
    """How much of the true sub-3 m relief z has: the correlation of the two inside `inner` (the product's
    own sub-3 m content is mostly its noise, so 1 - residual / energy would rank noise, not relief)."""
    return np.corrcoef(sub3m(z)[inner], sub3m(truth)[inner])[0, 1]


def relit_corr(z, truth, sun, inner):
    """How well z's shading under another sun matches the truth's (what relighting needs)."""
    z = np.where(np.isfinite(z), z, np.nanmean(z))
    return np.corrcoef(hillshade(z, RES, *sun)[inner], hillshade(truth, RES, *sun)[inner])[0, 1]


@pytest.fixture(scope="module")
def inner(site):
    m = np.zeros(site["truth"].shape, bool)
    m[8:-8, 8:-8] = True
    return m


@pytest.fixture(scope="module")
def single(site):
    sun = (30.0, 270.0)
    img = render(site["truth"], site["albedo"], sun)
    return img, sun, solve_tile([img], [sun], site["dtm"], RES, FAST)


def test_recovers_relief_the_dtm_misses(site, single, inner):
    truth, dtm = site["truth"], site["dtm"]
    _, _, r = single
    before, after = recovered(dtm, truth, inner), recovered(r.elevation, truth, inner)
    assert after > before + 0.03, (before, after)
    for other in ((10.0, 90.0), (10.0, 180.0)):  # relit under suns the map never saw
        assert relit_corr(r.elevation, truth, other, inner) > relit_corr(dtm, truth, other, inner) + 0.05
    # the low frequencies stay the DTM's: no drift, no tilt
    low = ndimage.gaussian_filter(np.nan_to_num(r.elevation - dtm), 8.0 / RES)
    assert np.abs(low[inner]).max() < 0.3
    assert r.albedo.shape == truth.shape and np.isfinite(r.albedo[inner]).all()
    assert 0.0 <= r.confidence.min() and r.confidence.max() <= 1.0 and r.confidence[inner].mean() > 0.3


def test_photometric_stereo_uses_every_map(site, single, inner):
    truth = site["truth"]
    img1, sun1, one = single
    sun2 = (30.0, 0.0)
    img2 = render(truth, site["albedo"], sun2) // 2 + 1  # another exposure too
    two = solve_tile([img1, img2], [sun1, sun2], site["dtm"], RES, FAST)
    assert recovered(two.elevation, truth, inner) > recovered(one.elevation, truth, inner) + 0.05
    # the slope across the first sun is what one map cannot see and the second one can
    ty = np.gradient(truth, RES)[0][inner]
    err = [np.sqrt(np.mean((np.gradient(np.nan_to_num(r.elevation), RES)[0][inner] - ty) ** 2)) for r in (one, two)]
    assert err[1] < err[0] - 0.02, err


def spikes(z, truth, product, where):
    """The worst error of z inside `where`, against the product's worst there."""
    where = where & np.isfinite(z) & np.isfinite(product)
    return float(np.abs(z - truth)[where].max()), float(np.abs(product - truth)[where].max())


def test_cast_shadows_make_no_spikes(site, inner):
    truth, dtm = site["truth"], site["dtm"]
    sun = (8.0, 270.0)  # long shadows over a good part of the site
    shadow = cast_shadows(truth, RES, *sun) & inner
    assert shadow.mean() > 0.15
    r = solve_tile([render(truth, site["albedo"], sun)], [sun], dtm, RES, FAST)
    worst, product_worst = spikes(r.elevation, truth, dtm, shadow)
    assert worst < product_worst + 0.3, (worst, product_worst)
    assert np.nanmax(np.abs(r.elevation - dtm)[shadow]) < 1.5  # shadows keep the DTM's heights, roughly


def test_albedo_patches_and_tracks_make_no_spikes(site, inner):
    truth, dtm = site["truth"], site["dtm"]
    rows, cols = np.mgrid[0:truth.shape[0], 0:truth.shape[1]]
    patch = np.hypot(rows - 80, cols - 170) < 24  # a dark 12 m patch (sand, a dust-devil scar)
    track = (np.abs(cols - 0.3 * rows - 60) < 3) | (np.abs(cols - 0.3 * rows - 72) < 3)  # two 1.5 m tracks
    albedo = site["albedo"] * np.where(patch, 0.55, 1.0) * np.where(track, 0.7, 1.0)
    sun = (30.0, 270.0)
    r = solve_tile([render(truth, albedo, sun)], [sun], dtm, RES, FAST)
    clean = solve_tile([render(truth, site["albedo"], sun)], [sun], dtm, RES, FAST)
    edges = ndimage.binary_dilation(patch | track, iterations=4) & ~ndimage.binary_erosion(patch | track, iterations=4)
    edges &= inner
    worst, product_worst = spikes(r.elevation, truth, dtm, edges)
    assert worst < product_worst + 0.3, (worst, product_worst)
    # the albedo change is taken as albedo, not as relief: the heights barely differ from a clean map's
    assert np.sqrt(np.nanmean((r.elevation - clean.elevation)[edges] ** 2)) < 0.1
    assert np.median(r.albedo[patch & inner]) < 0.75 * np.median(r.albedo[inner & ~patch & ~track])


def test_dtm_holes_and_blunders_make_no_spikes(site, inner):
    truth = site["truth"]
    rows, cols = np.mgrid[0:truth.shape[0], 0:truth.shape[1]]
    hole = np.hypot(rows - 128, cols - 70) < 20  # a 10 m hole
    bump = 3.0 * np.exp(-0.5 * (np.hypot(rows - 160, cols - 180) / 12.0) ** 2)  # a 3 m blunder
    blunder = bump > 0.5
    dtm = np.where(hole, np.nan, site["dtm"] + bump).astype(np.float32)
    sun = (30.0, 270.0)
    r = solve_tile([render(truth, site["albedo"], sun)], [sun], dtm, RES, FAST)
    filled = _fill_holes(dtm)  # the product across its hole: the solver's start
    assert np.isfinite(r.elevation[hole]).mean() > 0.8  # lit ground in a hole is still supported
    worst, product_worst = spikes(r.elevation, truth, filled, hole)
    assert worst < product_worst + 0.3, (worst, product_worst)
    assert r.confidence[hole].mean() < r.confidence[inner & ~hole].mean()
    worst, product_worst = spikes(r.elevation, truth, dtm, blunder)
    assert worst <= product_worst + 0.05, (worst, product_worst)  # a blunder is never made worse


def test_tiles_blend_without_seams(site, single):
    img, sun, whole = single
    cfg = replace(FAST, tile_px=128, pad_m=6.0)
    tiled = refine([img], [sun], site["dtm"], RES, cfg)
    d = tiled.elevation - whole.elevation
    assert np.sqrt(np.nanmean(d ** 2)) < 0.05
    # no step at the tile borders: the height change across them is like that anywhere else
    step = np.abs(np.diff(tiled.elevation, axis=1))
    assert np.nanmean(step[:, 127]) < 2.0 * np.nanmean(step) + 0.01


def invoke(*args):
    return CliRunner().invoke(app, ["sfs", *map(str, args)])


def test_command_writes_outputs_resumes_and_shards(site, tmp_path):
    sun = (30.0, 270.0)
    m = write_map(tmp_path, "map", render(site["truth"], site["albedo"], sun), site["grid"], sun)
    dtm = site["folder"] / "dtm.tif"
    out = tmp_path / "refined.tif"
    fast = ["--iterations", "5", "--tile-px", "128"]
    first = invoke(m, "--dtm", dtm, "--out", out, "--shard", "0/2", *fast)
    assert first.exit_code == 0, first.output
    assert not out.exists() and "still to solve" in first.output
    second = invoke(m, "--dtm", dtm, "--out", out, "--shard", "1/2", *fast)
    assert second.exit_code == 0, second.output
    assert not (tmp_path / "refined.tif.tiles").exists()
    z = read_geotiff(out)
    assert z.grid == read_grid(m) and z.data.dtype == np.float32
    for name in ("refined_confidence.tif", "refined_albedo.tif", "refined.json"):
        assert (tmp_path / name).exists()
    record = json.loads((tmp_path / "refined.json").read_text())
    assert record["map_suns"] == [[30.0, 270.0]] and record["tiles"] == 4
    rerun = invoke(m, "--dtm", dtm, "--out", out, *fast)  # done: nothing is solved again
    assert rerun.exit_code == 0 and "already made" in rerun.output, rerun.output
    whole = invoke(m, "--dtm", dtm, "--out", tmp_path / "again.tif", *fast)
    assert whole.exit_code == 0, whole.output
    np.testing.assert_allclose(read_geotiff(tmp_path / "again.tif").data, z.data, atol=1e-4)


def test_a_twin_that_finishes_first_leaves_no_tiles_behind(site, tmp_path, monkeypatch):
    """Found by probing: a second run of the same job, started before the first finished, re-made a tiles
    folder beside the finished outputs and said tiles were still to solve."""
    import martian_cli.sfs_files as sfs_files

    sun = (30.0, 270.0)
    m = write_map(tmp_path, "map", render(site["truth"], site["albedo"], sun), site["grid"], sun)
    out, fast = tmp_path / "refined.tif", ["--iterations", "2", "--tile-px", "128"]
    assert invoke(m, "--dtm", site["folder"] / "dtm.tif", "--out", out, *fast).exit_code == 0
    real, calls = sfs_files._finished, []

    def started_before_the_twin_finished(outs, key):  # the twin's outputs appear after this run's start
        calls.append(key)
        return None if len(calls) == 1 else real(outs, key)

    monkeypatch.setattr(sfs_files, "_finished", started_before_the_twin_finished)
    late = invoke(m, "--dtm", site["folder"] / "dtm.tif", "--out", out, *fast)
    assert late.exit_code == 0 and "already made" in late.output, late.output
    assert not (tmp_path / "refined.tif.tiles").exists()


def _bad(tmp_path, *args):
    out = tmp_path / "out" / "refined.tif"
    result = invoke(*args, "--out", out)
    assert result.exit_code == 2, result.output
    assert len(result.output.strip().splitlines()) == 1, result.output
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    return result.output


def test_bad_input_is_one_line_exit_2_nothing_written(site, tmp_path):
    grid, truth, albedo = site["grid"], site["truth"], site["albedo"]
    dtm = site["folder"] / "dtm.tif"
    img = render(truth, albedo, (30.0, 270.0))
    no_sun = write_map(tmp_path, "nosun", img, grid)
    assert "--map-sun" in _bad(tmp_path, no_sun, "--dtm", dtm)
    m = write_map(tmp_path, "map", img, grid, (30.0, 270.0))
    assert "horizon" in _bad(tmp_path, m, "--dtm", dtm, "--map-sun", "-5,270")
    assert "unknown azimuth convention" in _bad(tmp_path, m, "--dtm", dtm, "--map-sun", "30,270", "--az-convention", "east")
    other_crs = Grid(grid.x0, grid.y0, 1.0, 64, 64, MarsCRS(lat_ts_deg=0.0, lon0_deg=10.0))
    write_geotiff(tmp_path / "dtm_crs.tif", read_geotiff(dtm).data, other_crs)
    assert "CRS" in _bad(tmp_path, m, "--dtm", tmp_path / "dtm_crs.tif")
    small = read_geotiff(dtm)
    write_geotiff(tmp_path / "dtm_small.tif", small.data[:32, :32], small.grid.window(0, 0, 32, 32))
    assert "cover" in _bad(tmp_path, m, "--dtm", tmp_path / "dtm_small.tif")
    write_geotiff(tmp_path / "dtm_nan.tif", np.full(small.data.shape, np.nan, np.float32), small.grid)
    assert "no valid elevation" in _bad(tmp_path, m, "--dtm", tmp_path / "dtm_nan.tif")  # it wrote NaN rasters
    assert "--iterations 0:" in _bad(tmp_path, m, "--dtm", dtm, "--iterations", "0")  # each option by its name
    assert "--tile-px 8:" in _bad(tmp_path, m, "--dtm", dtm, "--tile-px", "8")
    assert "--sky 1.5:" in _bad(tmp_path, m, "--dtm", dtm, "--sky", "1.5")
    elsewhere = write_map(tmp_path, "elsewhere", img, Grid(grid.x0 + 5000.0, grid.y0, RES, grid.width, grid.height,
                                                              grid.crs), (30.0, 0.0))
    assert "different sites" in _bad(tmp_path, m, "--dtm", dtm, "--map", elsewhere)
    named = write_map(tmp_path, "named", img, grid, (30.0, 0.0), site_name="another-site")
    assert "different sites" in _bad(tmp_path, m, "--dtm", dtm, "--map", named)
    # a site folder's ortho shows that site (its site.json), found by probing: it was mixed in unchecked
    assert "different sites" in _bad(tmp_path, named, "--dtm", dtm, "--map", site["folder"] / "ortho.tif")
    shifted = write_map(tmp_path, "shifted", img, Grid(grid.x0 + 4.0, grid.y0, RES, grid.width, grid.height, grid.crs),
                        (30.0, 0.0))
    assert f"from ({grid.x0 + 4.0:.3f}" in _bad(tmp_path, m, "--dtm", dtm, "--map", shifted)  # the grids' origins
    assert "once per map" in _bad(tmp_path, m, "--dtm", dtm, "--map", write_map(tmp_path, "m2", img, grid, (30.0, 0.0)),
                                  "--map-sun", "30,270")
    # maps without a pixel of signal, found by probing: exit 0, the DTM back and "supported on 99%"
    nodata = write_map(tmp_path, "nodata", np.zeros_like(img), grid, (30.0, 270.0))  # integer maps: 0 is no data
    assert f"{nodata}: the map has no valid pixels" in _bad(tmp_path, nodata, "--dtm", dtm)
    nan = write_map(tmp_path, "nan", np.full(img.shape, np.nan, np.float32), grid, (30.0, 0.0))
    assert f"{nan}: the map has no valid pixels" in _bad(tmp_path, m, "--dtm", dtm, "--map", nan)


@pytest.mark.parametrize("target, message", [
    ("truth/surface.tif", "--out {site}/truth/surface.tif: is the true surface of the site in {site}/ (site.json)"),
    ("site.tif", "the record {site}/site.json: is the description of the site in {site}/")])
def test_the_site_s_own_files_are_not_overwritten(site, tmp_path, target, message):
    """Found by probing: `sfs ORTHO --out site/truth/surface.tif` replaced the true surface every render uses
    with a refined product DTM; `--out site/site.tif` would replace site.json with the run's record."""
    folder = tmp_path / "site"
    (folder / "truth").mkdir(parents=True)
    for name in ("site.json", "ortho.tif", "dtm.tif", "truth/surface.tif", "truth/albedo.tif"):
        (folder / name).write_bytes((site["folder"] / name).read_bytes())
    before = {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    result = invoke(folder / "ortho.tif", "--dtm", folder / "dtm.tif", "--map-sun", "30,270", "--out", folder / target,
                    "--iterations", "1")
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
    assert message.format(site=folder) in result.output, result.output
    assert "would overwrite it" in result.output
    assert {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()} == before  # nothing changed, nothing added


def test_a_map_without_contrast_is_warned_of_and_support_needs_an_image(site, tmp_path):
    """Found by probing: a constant map was solved without a word, and pixels no map shows counted as
    supported (a map all no-data was "supported on 99%")."""
    grid, dtm, sun = site["grid"], site["folder"] / "dtm.tif", (30.0, 270.0)
    fast = ["--iterations", "2", "--tile-px", "128"]
    flat = write_map(tmp_path, "flat", np.full(grid.shape, 128, np.uint8), grid, sun)
    res = invoke(flat, "--dtm", dtm, "--out", tmp_path / "flat_z.tif", *fast)
    assert res.exit_code == 0, res.output
    warning = [line for line in res.output.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and f"{flat}: every valid pixel of the map is 128" in warning[0], res.output
    half = render(site["truth"], site["albedo"], sun)
    half[:, : grid.width // 2] = 0  # the western half without data
    m = write_map(tmp_path, "half", half, grid, sun)
    res = invoke(m, "--dtm", dtm, "--out", tmp_path / "half_z.tif", *fast)
    assert res.exit_code == 0 and "warning" not in res.output, res.output
    record = json.loads((tmp_path / "half_z.json").read_text())
    assert 0.4 < record["supported_fraction"] <= 0.5
    assert np.isfinite(read_geotiff(tmp_path / "half_z.tif").data).mean() > 0.9  # the DTM's heights stay there


def test_bench_names_the_sfs_variant():
    from mbl.bench.accuracy import check_matchers, split_variant

    assert split_variant("disk-lg+sfs+relight") == ("disk-lg", True)
    check_matchers(["disk-lg+relight", "disk-lg+sfs+relight"], {})
