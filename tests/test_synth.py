"""The synthetic Mars site: deterministic, georeferenced, and its products degrade the truth as a
HiRISE stereo DTM and ortho do (smoothing, noise, holes; albedo or baked-in shading)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from martian_cli.errors import UserError
from martian_cli.frames import MARS_RADIUS_M
from martian_cli.geotiff import read_grid
from martian_cli.shading import shade
from martian_cli.site import default_site, load_site
from martian_cli.synth import synth_site
from martian_cli.synth_products import DTM_NOISE_RMS_M, ORTHO_DN_PER_ALBEDO, smooth_to_dtm

SUN = (30.0, 250.0)


@pytest.fixture(scope="module")
def baked_site(tmp_path_factory):
    """192 m, enough craters for size statistics, with the acquisition sun baked into the ortho."""
    return synth_site(tmp_path_factory.mktemp("baked"), seed=11, size_m=192.0, bake_sun=SUN)


def _layers(site):
    return {k: site.read(k) for k in ("dtm", "ortho", "truth_surface", "truth_albedo")}


def test_same_seed_same_files_other_seed_differs(tmp_path):
    a = synth_site(tmp_path / "a", seed=3, size_m=64.0)
    b = synth_site(tmp_path / "b", seed=3, size_m=64.0)
    c = synth_site(tmp_path / "c", seed=4, size_m=64.0)
    for layer in ("dtm", "ortho", "truth_surface", "truth_albedo"):
        assert a.path(layer).read_bytes() == b.path(layer).read_bytes(), layer
        assert a.path(layer).read_bytes() != c.path(layer).read_bytes(), layer
    assert (tmp_path / "a" / "site.json").read_text() == (tmp_path / "b" / "site.json").read_text()


def test_grids_agree_and_are_centred_on_the_site(tiny_site):
    lat, lon = tiny_site.center_latlon
    layers = _layers(tiny_site)
    dtm_grid = layers["dtm"].grid
    assert dtm_grid.res == 1.0 and dtm_grid.shape == (128, 128)
    for name in ("ortho", "truth_surface", "truth_albedo"):
        g = layers[name].grid
        assert g.res == 0.25 and g.shape == (512, 512), name
        assert g.bounds == pytest.approx(dtm_grid.bounds, abs=1e-9), name
        assert g.crs.same_as(dtm_grid.crs)
    assert dtm_grid.x0 == -64.0
    assert dtm_grid.y0 == pytest.approx(MARS_RADIUS_M * math.radians(lat) + 64.0)
    assert dtm_grid.crs.lat_ts_deg == lat and dtm_grid.crs.lon0_deg == lon
    c_lat, c_lon = dtm_grid.crs.to_latlon(*dtm_grid.center)
    assert (float(c_lat), float(c_lon)) == pytest.approx((lat, lon), abs=1e-9)
    assert read_grid(tiny_site.path("ortho")) == layers["ortho"].grid


def test_gdal_reads_a_mars_crs(tiny_site):
    rasterio = pytest.importorskip("rasterio")
    for layer in ("dtm", "ortho", "truth_surface"):
        grid = read_grid(tiny_site.path(layer))
        with rasterio.open(tiny_site.path(layer)) as ds:
            t = ds.transform
            assert (t.a, -t.e, t.c, t.f) == pytest.approx((grid.res, grid.res, grid.x0, grid.y0))
            wkt = ds.crs.to_wkt()
            assert "3396190" in wkt and "Equirectangular" in wkt.replace("_", "")
            if layer == "dtm":
                assert np.isnan(ds.nodata)


def test_provenance_says_what_is_truth_and_what_is_product(tiny_site):
    meta = load_site(tiny_site.folder).meta
    roles = {k: v["role"] for k, v in meta["files"].items()}
    assert roles == {"dtm": "product", "ortho": "product", "truth_surface": "truth", "truth_albedo": "truth"}
    prov = meta["provenance"]
    assert prov["generator"] == "martian_cli.synth.synth_site" and prov["seed"] == 7
    assert prov["parameters"]["size_m"] == 128.0 and prov["parameters"]["bake_sun"] is None
    assert prov["products"]["dtm"]["noise_rms_m"] == DTM_NOISE_RMS_M
    assert prov["truth"]["n_craters_on_site"] == len(meta["truth_craters"]["rows"]) > 0


def test_dtm_loses_the_sub_metre_relief(baked_site):
    """Energy at wavelengths under 4 m: the product DTM keeps a few percent of the truth's."""
    layers = _layers(baked_site)
    truth, dtm = layers["truth_surface"].data, layers["dtm"].data
    m = dtm.shape[0]
    truth_1m = truth.reshape(m, 4, m, 4).mean(axis=(1, 3))
    dtm = np.where(np.isnan(dtm), smooth_to_dtm(truth), dtm)  # holes filled smoothly
    window = np.outer(np.hanning(m), np.hanning(m))  # no edge leakage into high frequencies
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(m), np.fft.fftfreq(m)))

    def high(a):
        return (np.abs(np.fft.fft2((a - a.mean()) * window)) ** 2)[f > 0.25].sum()

    assert high(dtm) < 0.05 * high(truth_1m)
    # and the truth does have sub-DTM relief (rocks, ripples, small craters) to lose
    assert np.sqrt(np.mean((truth_1m - smooth_to_dtm(truth)) ** 2)) > 0.03


def test_dtm_noise_is_quarter_metre_and_correlated(baked_site):
    layers = _layers(baked_site)
    residual = layers["dtm"].data - smooth_to_dtm(layers["truth_surface"].data)
    ok = ~np.isnan(residual)
    rms = float(np.sqrt(np.mean(residual[ok] ** 2)))
    assert 0.2 < rms < 0.3
    pair = ok[:, :-1] & ok[:, 1:]
    lag1 = np.corrcoef(residual[:, :-1][pair], residual[:, 1:][pair])[0, 1]
    assert lag1 > 0.8  # spatially correlated, not white


def test_dtm_has_a_few_nan_holes_and_truth_has_none(tiny_site, baked_site):
    for site in (tiny_site, baked_site):
        dtm = site.dtm().data
        assert dtm.dtype == np.float32
        holes, count = ndimage.label(np.isnan(dtm))
        assert 2 <= count <= 12
        assert np.isnan(dtm).mean() < 0.03
        assert np.isfinite(site.read("truth_surface").data).all()


def test_albedo_and_default_ortho(tiny_site):
    albedo = tiny_site.read("truth_albedo").data
    ortho = tiny_site.ortho().data
    assert albedo.dtype == np.float32 and 0.0 < albedo.min() and albedo.max() <= 1.0
    assert 0.15 < albedo.mean() < 0.3  # Mars: dust ~0.27, bedrock ~0.2, dark sand ~0.12
    assert ortho.dtype == np.uint8 and ortho.std() > 5
    expected = np.clip(np.round(albedo * ORTHO_DN_PER_ALBEDO), 0, 255)
    assert np.array_equal(ortho, expected.astype(np.uint8))


def test_baked_ortho_carries_the_acquisition_sun(baked_site):
    layers = _layers(baked_site)
    truth, ortho = layers["truth_surface"].data, layers["ortho"].data.astype(np.float64)
    here = shade(truth, 0.25, *SUN).ravel()
    opposite = shade(truth, 0.25, SUN[0], SUN[1] + 180.0).ravel()
    assert np.corrcoef(ortho.ravel(), here)[0, 1] > 0.6
    assert np.corrcoef(ortho.ravel(), opposite)[0, 1] < 0.0
    # divided by the albedo it is the shading itself (up to 8-bit rounding and saturation)
    ratio = ortho / (layers["truth_albedo"].data.astype(np.float64) * ORTHO_DN_PER_ALBEDO)
    assert np.corrcoef(ratio.ravel(), here)[0, 1] > 0.99
    assert baked_site.meta["provenance"]["products"]["ortho"]["baked_sun"]["azimuth_deg"] == SUN[1]


def test_crater_sizes_follow_a_power_law(baked_site):
    rows = np.array(baked_site.meta["truth_craters"]["rows"])
    d = rows[:, 2]
    assert d.min() >= 2.0 and d.max() <= 100.0 and len(d) > 50
    slope = len(d) / np.log(d / 2.0).sum()  # maximum-likelihood cumulative slope of N(>D) ~ D^-b
    assert 1.3 < slope < 2.4
    assert (d > 4).sum() > 2 * (d > 8).sum() > 0


def test_a_crater_in_the_truth_is_a_crater_in_the_products(baked_site):
    """The best-kept large crater: a bowl in the product DTM, and its sunward inner wall (facing
    away from the sun) darker than its far wall in the baked ortho."""
    rows = np.array(baked_site.meta["truth_craters"]["rows"])
    dtm, ortho = baked_site.dtm(), baked_site.ortho()
    xmin, ymin, xmax, ymax = dtm.grid.bounds
    margin = rows[:, 2] + 5.0
    inside = (rows[:, 0] - margin > xmin) & (rows[:, 0] + margin < xmax) \
        & (rows[:, 1] - margin > ymin) & (rows[:, 1] + margin < ymax)
    kept = rows[inside & (rows[:, 3] < 0.5) & (rows[:, 2] >= 8.0)]
    x, y, d, _ = kept[np.argmax(kept[:, 2])]
    col, row = dtm.grid.world_to_pixel(x, y)
    r = 0.5 * d
    yy, xx = np.mgrid[0:dtm.grid.height, 0:dtm.grid.width]
    dist = np.hypot(xx - col, yy - row) * dtm.grid.res
    floor = np.nanmean(dtm.data[dist < 0.3 * r])
    rim = np.nanmean(dtm.data[(dist > 0.9 * r) & (dist < 1.2 * r)])
    assert rim - floor > 0.05 * d
    el, az = SUN
    ux, uy = math.sin(math.radians(az)), math.cos(math.radians(az))  # towards the sun
    near = ortho.grid.world_to_pixel(x + 0.6 * r * ux, y + 0.6 * r * uy)
    far = ortho.grid.world_to_pixel(x - 0.6 * r * ux, y - 0.6 * r * uy)

    def mean_at(cr, k=3):
        c, rr = int(round(float(cr[0]))), int(round(float(cr[1])))
        return ortho.data[rr - k:rr + k + 1, c - k:c + k + 1].mean()

    assert mean_at(near) < mean_at(far)


def test_bad_parameters_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="whole number of metres"):
        synth_site(tmp_path / "a", size_m=10.5)
    with pytest.raises(UserError, match="above the horizon"):
        synth_site(tmp_path / "b", size_m=64.0, bake_sun=(-5.0, 90.0))
    with pytest.raises(UserError, match="latitude"):
        synth_site(tmp_path / "c", size_m=64.0, center_lat=89.0)
    with pytest.raises(UserError, match="non-negative"):
        synth_site(tmp_path / "d", seed=-1, size_m=64.0)
    assert not any(tmp_path.iterdir())


def test_default_site_is_made_once_and_cached(default_site_env):
    site = default_site()  # the built-in 512 m site, seed 0 (seconds; no time assertion)
    assert site.folder.is_relative_to(default_site_env)
    assert site.dtm().grid.shape == (512, 512) and site.ortho().grid.shape == (2048, 2048)
    stamp = (site.folder / "site.json").stat().st_mtime_ns
    again = default_site()
    assert again.folder == site.folder and (site.folder / "site.json").stat().st_mtime_ns == stamp


def test_site_style_changes_the_make_up(tmp_path):
    from martian_cli.synth import SiteStyle

    base = synth_site(tmp_path / "base", seed=5, size_m=128.0)
    rough = synth_site(tmp_path / "rough", seed=5, size_m=128.0, style=SiteStyle(rocks=3.0, relief=2.0))
    pb, pr = base.meta["provenance"]["truth"], rough.meta["provenance"]["truth"]
    assert pr["n_rocks"] > 2 * pb["n_rocks"]
    assert base.read("truth_surface").data.std() < rough.read("truth_surface").data.std()
    with pytest.raises(UserError, match="site style"):
        SiteStyle(sand=-1.0).check()


def test_stereo_failures_interpolate_and_blunder_only_when_asked(tmp_path):
    plain = synth_site(tmp_path / "plain", seed=6, size_m=256.0)
    failed = synth_site(tmp_path / "failed", seed=6, size_m=256.0, stereo_failures=True)
    info = failed.meta["provenance"]["products"]["dtm"]["stereo_failures"]
    assert plain.meta["provenance"]["products"]["dtm"]["stereo_failures"] is None
    assert 0.0 < info["interpolated_fraction"] < 0.5
    a, b = plain.read("dtm").data, failed.read("dtm").data
    assert np.array_equal(np.isnan(a), np.isnan(b))  # holes stay holes
    changed = np.abs(a - b) > 0.05
    assert changed.mean() > 0.01
    # the truth and the ortho are the same site
    assert plain.path("ortho").read_bytes() == failed.path("ortho").read_bytes()
