"""MARTIAN renders of sites (martian_cli.render, `mars-mbl render`): small real Cycles renders."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from martian_cli.blender import RenderSettings
from martian_cli.errors import UserError
from martian_cli.frames import MARS_RADIUS_M, Grid, MarsCRS, PinholeCamera
from martian_cli.geotiff import Raster, read_geotiff
from martian_cli.render import (
    MapRequest,
    ObservationRequest,
    SiteRenderer,
    even_tiles,
    make_sun,
    render,
)
from martian_cli.render_terrain import coarser_spacing, mesh_spacing, sample_lattice
from martian_cli.site import sample_bilinear, sample_pixels
from martian_cli.site_folder import write_site

LAT, LON = 18.4, 77.45
CAM = PinholeCamera.from_lens(96, 72, 32.0, 80.0)  # f = 38.4 px
FAST = RenderSettings(samples=4, device="cpu")


def _grid(size_m: float, res: float) -> Grid:
    crs = MarsCRS(lat_ts_deg=LAT, lon0_deg=LON)
    n = int(round(size_m / res))
    return Grid(-size_m / 2, MARS_RADIUS_M * math.radians(LAT) + size_m / 2, res, n, n, crs)


def _centres(g: Grid):
    x, _ = g.pixel_to_world(np.arange(g.width), 0)
    _, y = g.pixel_to_world(0, np.arange(g.height))
    return np.meshgrid(x, y)


def hills(x, y, y_mid):
    return -2500.0 + 3.0 * np.sin(x / 9.0) * np.cos((y - y_mid) / 7.0) + 0.05 * x


MARKER = (5.125, -3.125)  # east, north of the site centre: the centre of an ortho pixel


@pytest.fixture(scope="module")
def dtm_site(tmp_path_factory):
    """64 m, DTM only (1 m posts of smooth hills) and a 0.25 m ortho with one bright marker pixel."""
    gd, go = _grid(64.0, 1.0), _grid(64.0, 0.25)
    y_mid = go.center[1]
    X, Y = _centres(gd)
    dtm = hills(X, Y, y_mid).astype(np.float32)
    dtm[40:42, 10:12] = np.nan  # a no-data hole
    ortho = np.full(go.shape, 40, np.uint8)
    c, r = go.world_to_pixel(go.center[0] + MARKER[0], y_mid + MARKER[1])
    ortho[int(round(r)), int(round(c))] = 255
    return write_site(tmp_path_factory.mktemp("dtm_site"), "hills", LAT, LON,
                      {"dtm": Raster(dtm, gd), "ortho": Raster(ortho, go)}, {"generator": "test"})


PILLAR = (6.0, -4.0, 5.0)  # centre east, north of the site centre and height, metres; 2 m x 2 m


@pytest.fixture(scope="module")
def pillar_site(tmp_path_factory):
    """48 m of flat ground with one pillar in the true surface (the DTM is flat: products miss it)."""
    gt, gd = _grid(48.0, 0.25), _grid(48.0, 1.0)
    cx, cy = gt.center
    X, Y = _centres(gt)
    surface = np.full(gt.shape, -2500.0, np.float32)
    surface[(np.abs(X - cx - PILLAR[0]) < 1.0) & (np.abs(Y - cy - PILLAR[1]) < 1.0)] += PILLAR[2]
    layers = {"dtm": Raster(np.full(gd.shape, -2500.0, np.float32), gd),
              "ortho": Raster(np.full(gt.shape, 100, np.uint8), gt),
              "truth_surface": Raster(surface, gt), "truth_albedo": Raster(np.full(gt.shape, 0.25, np.float32), gt)}
    return write_site(tmp_path_factory.mktemp("pillar_site"), "pillar", LAT, LON, layers, {"generator": "test"})



# ------------------------------------------------------------------------------------- geometry

def test_map_depth_and_georeferencing_give_back_elevation(dtm_site, tmp_path):
    import rasterio

    written = render(tmp_path, dtm_site.folder, {"el": 40, "az": 200}, FAST, MapRequest(res=0.5), None,
                     show_progress=False)
    assert [p.name for p in written] == ["map.tif", "map_depth.tif", "map_truth_depth.tif", "map.json"]
    meta = json.loads((tmp_path / "maps" / "map.json").read_text())
    z_top = meta["z_top"]
    dtm = dtm_site.dtm()
    for layer in ("map_depth", "map_truth_depth"):
        r = read_geotiff(tmp_path / "maps" / f"{layer}.tif")
        X, Y = _centres(r.grid)
        elevation = z_top - r.data
        expected = sample_bilinear(dtm, X, Y)
        ok = np.isfinite(expected) & np.isfinite(elevation)
        assert ok.mean() > 0.95
        assert np.max(np.abs(elevation[ok] - expected[ok])) < 0.05, layer
    with rasterio.open(tmp_path / "maps" / "map.tif") as ds:  # GDAL reads the georeferencing
        g = read_geotiff(tmp_path / "maps" / "map.tif").grid
        assert ds.dtypes[0] == "uint8" and (ds.width, ds.height) == (128, 128)
        assert ds.transform.a == pytest.approx(0.5) and ds.transform.c == pytest.approx(g.x0)
        assert ds.transform.f == pytest.approx(g.y0)
    assert g.x0 == pytest.approx(dtm.grid.x0) and g.y0 == pytest.approx(dtm.grid.y0)
    assert meta["surfaces"]["depth"].startswith("dtm") and meta["grid"]["res"] == 0.5


def test_observation_depth_and_marker_match_the_camera_model(dtm_site, tmp_path):
    cx, cy = dtm_site.dtm().grid.center
    obs = ObservationRequest("tilted", cx + 2.0, cy - 1.0, 10.0, yaw=35.0, pitch=10.0, roll=4.0, camera=CAM)
    render(tmp_path, dtm_site.folder, {"el": 50, "az": 100}, RenderSettings(samples=16, device="cpu"), None, obs,
           show_progress=False)
    meta = json.loads((tmp_path / "queries" / "tilted.json").read_text())
    cam = PinholeCamera.from_dict(meta["camera"])
    assert meta["camera"]["model"] == "pinhole" and meta["altitude_agl"] == 10.0
    R, C = np.array(meta["R_world_from_cam"]), np.array(meta["center_world"])
    depth = np.load(tmp_path / "queries" / "tilted_depth.npz")["depth"]
    assert depth.dtype == np.float32 and depth.shape == (72, 96)
    # DTM posts projected with K and the pose land where the rendered depth says they are
    dtm = dtm_site.dtm()
    X, Y = _centres(dtm.grid)
    pts = np.stack([X.ravel(), Y.ravel(), dtm.data.ravel()], 1)
    pts = pts[np.isfinite(pts[:, 2])]
    uv, zc = cam.project(R, C, pts)
    inside = (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 2) & (uv[:, 1] > 1) & (uv[:, 1] < cam.height - 2) & (zc > 0)
    rendered = sample_pixels(depth, uv[inside, 0], uv[inside, 1])
    ok = np.isfinite(rendered)
    assert ok.sum() > 300
    assert np.max(np.abs(rendered[ok] - zc[inside][ok])) < 0.05
    # the ortho's marker pixel, a known 3-D point on the terrain, appears at its projection
    mx, my = cx + MARKER[0], cy + MARKER[1]
    uv, _ = cam.project(R, C, np.array([[mx, my, float(sample_bilinear(dtm, mx, my))]]))
    u, v = uv[0]
    img = cv2.imread(str(tmp_path / "queries" / "tilted.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
    u0, v0 = int(round(u)), int(round(v))
    win = img[v0 - 4:v0 + 5, u0 - 4:u0 + 5]
    w = np.clip(win - 1.5 * np.median(win), 0, None)
    vv, uu = np.mgrid[v0 - 4:v0 + 5, u0 - 4:u0 + 5]
    assert math.hypot((w * uu).sum() / w.sum() - u, (w * vv).sum() / w.sum() - v) < 0.5


def _shadow(folder, tmp_path, el, az):
    out = tmp_path / f"el{el}"
    render(out, folder, {"el": el, "az": az}, FAST, MapRequest(), None, show_progress=False)
    m = read_geotiff(out / "maps" / "map.tif")
    X, Y = _centres(m.grid)
    cx, cy = m.grid.center
    dx, dy = X - cx - PILLAR[0], Y - cy - PILLAR[1]
    pillar = (np.abs(dx) < 1.3) & (np.abs(dy) < 1.3)
    img = m.data.astype(np.float64)
    dark = (img < 0.5 * np.median(img)) & ~pillar
    return dx[dark], dy[dark]


def test_pillar_shadow_points_away_from_the_sun_and_lengthens_as_it_sets(pillar_site, tmp_path):
    az = 120.0
    lengths = {}
    for el in (30.0, 20.0):
        dx, dy = _shadow(pillar_site.folder, tmp_path, el, az)
        assert dx.size > 50
        direction = math.degrees(math.atan2(dx.mean(), dy.mean())) % 360.0  # compass, of the shadow centroid
        assert abs((direction - (az + 180.0) + 180.0) % 360.0 - 180.0) < 1.0
        u = np.array([math.sin(math.radians(az + 180)), math.cos(math.radians(az + 180))])
        lengths[el] = float(np.max(dx * u[0] + dy * u[1]))
        # from the pillar's centre: the shadow of its top edge plus up to half its diagonal
        assert PILLAR[2] / math.tan(math.radians(el)) < lengths[el] < PILLAR[2] / math.tan(math.radians(el)) + 1.6
    assert lengths[20.0] > lengths[30.0] + 4.0


def test_tiles_join_without_seams(tiny_site):
    r = SiteRenderer(tiny_site, FAST)
    sun = make_sun(tiny_site, 25.0, 210.0)
    grid = r.map_grid(None, 0.5).window(32, 32, 128, 128)
    whole = r.render_map(sun, grid, tile_px=128)
    tiled = r.render_map(sun, grid, tile_px=64)
    assert np.allclose(whole["truth_depth"], tiled["truth_depth"], atol=1e-3, equal_nan=True)
    for rows in (slice(0, 64), slice(64, 128)):
        for cols in (slice(0, 64), slice(64, 128)):
            a, b = whole["radiance"][rows, cols].mean(), tiled["radiance"][rows, cols].mean()
            assert abs(b / a - 1.0) < 0.02


@pytest.mark.parametrize("alt, pitch, roll", [(15.0, 0.0, 0.0), (30.0, 12.0, -8.0), (60.0, 5.0, 20.0)])
def test_the_footprint_is_conservative_and_local(tiny_site, alt, pitch, roll):
    """Each corner lies at or beyond where its ray first meets the true surface (so a footprint inside the
    site means the view is), and nearer than the site's lowest plane would put it (a crater elsewhere in
    view does not widen every corner: a rugged site judged a 60 m view 135 m wide)."""
    r = SiteRenderer(tiny_site, FAST)
    cam = PinholeCamera.from_lens(320, 240, 8.0, 10.0)
    pose = r.pose(altitude_agl=alt, yaw=30.0, pitch=pitch, roll=roll)
    corners, d = r.footprint(cam, pose)
    C = pose.center_world
    for corner, ray in zip(corners, d, strict=True):
        t_fp = (corner - C)[2] / ray[2]
        ts = np.arange(0.0, t_fp * 1.5, 0.02)
        pts = C + ts[:, None] * ray
        z = sample_bilinear(r.surface, pts[:, 0], pts[:, 1])
        below = np.nonzero(np.nan_to_num(pts[:, 2] - z, nan=1.0) <= 0)[0]
        t_hit = ts[below[0]] if below.size else np.inf
        assert t_fp >= t_hit - 0.05
        assert t_fp < (r.z_min - C[2]) / ray[2] - 1e-6 or np.isclose(corner[2], r.z_min)


def test_a_map_a_pixel_wider_than_its_tiles_renders_whole(tiny_site):
    """1-3 px past a multiple of the tile once left a sliver tile Blender cannot render (a traceback)."""
    r = SiteRenderer(tiny_site, FAST)
    grid = r.map_grid(None, 0.5).window(32, 32, 129, 131)
    out = r.render_map(make_sun(tiny_site, 25.0, 210.0), grid, tile_px=128)
    assert out["radiance"].shape == out["truth_depth"].shape == (131, 129)
    assert np.isfinite(out["truth_depth"]).all() and (out["radiance"] > 0).mean() > 0.9


@pytest.mark.parametrize("n, tile", [(1025, 1024), (129, 128), (64, 64), (3000, 1024), (4, 1024)])
def test_even_tiles_cover_the_map_without_slivers(n, tile):
    tiles = even_tiles(n, tile)
    assert tiles[0][0] == 0 and sum(size for _, size in tiles) == n
    assert all(a + size == b for (a, size), (b, _) in zip(tiles[:-1], tiles[1:], strict=True))
    sizes = [size for _, size in tiles]
    assert max(sizes) <= tile and max(sizes) - min(sizes) <= 1 and len(tiles) == -(-n // tile)


def test_a_map_too_small_to_render_is_refused(render_cli, tiny_site, tmp_path, no_blender):
    res = render_cli("--no-obs", "--el", 30, "--az", 0, "--site", tiny_site.folder, "--res", 50, "--out", tmp_path / "o")
    assert res.exit_code == 2, res.output
    assert "too small to render: at least 4 px" in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_same_pose_and_sun_give_identical_observations(tiny_site, tmp_path):
    obs = ObservationRequest(altitude_agl=25.0, yaw=20.0, camera=CAM)
    for run in ("a", "b"):
        render(tmp_path / run, tiny_site.folder, {"el": 35, "az": 80}, FAST, None, obs, show_progress=False)
    q = "queries/obs_0000"
    assert (tmp_path / "a" / f"{q}.png").read_bytes() == (tmp_path / "b" / f"{q}.png").read_bytes()
    da, db = (np.load(tmp_path / run / f"{q}_depth.npz")["depth"] for run in "ab")
    assert np.array_equal(da, db, equal_nan=True)


# ------------------------------------------------------------------------------------ sampling

def test_lattice_keeps_source_samples_and_upsamples_smoothly(dtm_site):
    dtm = dtm_site.dtm()
    b = dtm.grid.bounds
    same = sample_lattice(dtm, b, 1.0)
    assert np.array_equal(same.z[1:-1, 1:-1][np.isfinite(dtm.data)], dtm.data[np.isfinite(dtm.data)])
    fine = sample_lattice(dtm, b, mesh_spacing(1.0, 0.3))
    assert fine.spacing == pytest.approx(0.25)
    xs = fine.x0 + np.arange(fine.z.shape[1]) * fine.spacing
    ys = fine.y0 - np.arange(fine.z.shape[0]) * fine.spacing
    X, Y = np.meshgrid(xs, ys)
    truth = hills(X, Y, dtm.grid.center[1])
    col, row = dtm.grid.world_to_pixel(X, Y)
    near_hole = (np.abs(row - 40.5) < 4) & (np.abs(col - 10.5) < 4)  # hole filling bends the spline there
    ok = np.isfinite(fine.z) & ~near_hole & (col > 2) & (row > 2) & (col < 61) & (row < 61)
    assert np.max(np.abs(fine.z[ok] - truth[ok])) < 0.02  # cubic through 1 m posts
    assert np.isnan(fine.z).any()  # the hole stays open
    assert mesh_spacing(0.25, 0.8) == pytest.approx(0.75)
    steps = [0.0625]
    while steps[-1] < 0.75:
        steps.append(coarser_spacing(0.25, steps[-1]))
    assert steps == pytest.approx([0.0625, 0.25 / 3, 0.125, 0.25, 0.5, 0.75])


def test_sun_from_a_time_uses_mars24_and_the_heliocentric_distance(tiny_site):
    from martian_cli.sun import solar_irradiance_w_m2, sun_for

    lat, lon = tiny_site.center_latlon
    s = make_sun(tiny_site, date="2031-05-10", lmst="15:00")
    ref = sun_for(lat, lon, date="2031-05-10", lmst="15:00")
    assert s.elevation_deg == pytest.approx(ref.elevation_deg) and s.azimuth_deg == pytest.approx(ref.azimuth_deg)
    assert s.irradiance_w_m2 == pytest.approx(solar_irradiance_w_m2(ref.utc)) != 590.0
    assert s.to_dict()["lmst"] == "15:00:00"
    with pytest.raises(UserError, match="below the horizon"):
        make_sun(tiny_site, date="2031-05-10", lmst="01:00")
    assert make_sun(None, 10.0, 90.0, az_convention="martian").azimuth_deg == 0.0
    assert make_sun(None, 10.0, 0.0, az_convention="martian").azimuth_deg == 90.0


# ----------------------------------------------------------------------------------------- CLI

def test_cli_renders_map_and_observation(render_cli, tiny_site, tmp_path):
    res = render_cli("--el", 10, "--az", 180, "--site", tiny_site.folder, "--out", tmp_path, "--res", 2, "--alt", 30,
              "--size", "96x72", "--samples", 2, "--bits", 16)
    assert res.exit_code == 0, res.output
    names = {"maps/map.tif", "maps/map_depth.tif", "maps/map_truth_depth.tif", "maps/map.json",
             "queries/obs_0000.png", "queries/obs_0000_depth.npz", "queries/obs_0000.json"}
    assert {str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file()} == names
    for n in names:
        assert n in res.stdout
    q = json.loads((tmp_path / "queries" / "obs_0000.json").read_text())
    assert set(q["camera"]) == {"model", "width", "height", "fx", "fy", "cx", "cy"}
    assert q["site"] == tiny_site.name and q["altitude_agl"] == 30.0
    assert q["center_world"][:2] == pytest.approx(list(tiny_site.dtm().grid.center))
    assert np.allclose(q["R_world_from_cam"], [[1, 0, 0], [0, -1, 0], [0, 0, -1]])  # nadir, north up
    assert q["sun"]["elevation_deg"] == 10.0 and q["sun"]["azimuth_deg"] == 180.0
    m = json.loads((tmp_path / "maps" / "map.json").read_text())
    assert m["surfaces"]["image"] == "truth_surface" and "z_top - depth" in m["depth_definition"]
    assert cv2.imread(str(tmp_path / "queries" / "obs_0000.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16


@pytest.mark.parametrize("args, message", [
    (["--el", 10, "--az", 0, "--engine", "eevee"], "unknown engine"),
    (["--el", -1, "--az", 0], "outside 0..90"),
    (["--el", 95, "--az", 0], "outside 0..90"),
    (["--el", 10, "--az", 0, "--alt", -5], "below the terrain"),
    (["--el", 10, "--az", 0, "--alt", 400], "footprint"),
    (["--el", 10, "--az", 0, "--xy", "0,0"], "no terrain under the camera"),
    (["--el", 10, "--az", 0, "--pitch", 70], "horizon"),
    (["--el", 10], "--el and --az"),
    (["--el", 10, "--az", 0, "--region", "0,0,1,1"], "leaves the site"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(render_cli, tiny_site, tmp_path, args, message):
    res = render_cli(*args, "--site", tiny_site.folder, "--out", tmp_path / "out")
    assert res.exit_code == 2
    assert message in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "out").exists()


def test_a_hole_in_the_surface_under_the_camera_is_named_as_such(render_cli, tiny_site, tmp_path):
    """Found by probing: a DTM hole at an imported site's centre was reported as a camera off the site."""
    import shutil

    from martian_cli.geotiff import read_geotiff, write_geotiff

    site = tmp_path / "site"
    shutil.copytree(tiny_site.folder, site)
    surface = read_geotiff(site / "truth" / "surface.tif")
    h, w = surface.data.shape
    surface.data[h // 2 - 8:h // 2 + 8, w // 2 - 8:w // 2 + 8] = np.nan
    write_geotiff(site / "truth" / "surface.tif", surface.data, surface.grid)
    res = render_cli("--el", 10, "--az", 0, "--site", site, "--out", tmp_path / "out")
    assert res.exit_code == 2 and "no data under the camera" in res.output and "--xy" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_missing_site_is_one_line(render_cli, tmp_path):
    res = render_cli("--el", 10, "--az", 0, "--site", tmp_path / "nowhere", "--out", tmp_path / "out")
    assert res.exit_code == 2 and "not a site folder" in res.output
    assert not (tmp_path / "out").exists()



def test_default_site_pose_is_nadir_at_100m_over_the_centre(tiny_site):
    r = SiteRenderer(tiny_site)
    p = r.pose()
    assert p.altitude_agl == 100.0 == ObservationRequest().altitude_agl
    assert p.center_world[:2] == pytest.approx(list(tiny_site.dtm().grid.center))
    assert np.allclose(p.R_world_from_cam, np.diag([1.0, -1.0, -1.0]))


def test_the_recorded_yaw_is_normalised_like_sun_azimuths(tiny_site):
    """Found by probing (issue 15): --yaw 720 was recorded as 720; --az 360 is recorded as 0."""
    r = SiteRenderer(tiny_site)
    for yaw, recorded in ((720.0, 0.0), (-90.0, 270.0), (405.0, 45.0)):
        pose = r.pose(yaw=yaw)
        assert pose.attitude["yaw_deg"] == pytest.approx(recorded)
        assert np.allclose(pose.R_world_from_cam, r.pose(yaw=recorded).R_world_from_cam)


def test_vertex_budget_coarsens_the_mesh(tiny_site):
    cam = PinholeCamera.from_lens(64, 48, 32.0, 80.0)
    pose = SiteRenderer(tiny_site, FAST).pose(altitude_agl=20.0)
    fine = SiteRenderer(tiny_site, FAST).render_observation(make_sun(None, 40, 180), cam, pose)
    small = SiteRenderer(tiny_site, FAST, max_vertices=20_000).render_observation(make_sun(None, 40, 180), cam, pose)
    assert small["mesh_spacing_m"] > fine["mesh_spacing_m"]
    ok = np.isfinite(small["depth"]) & np.isfinite(fine["depth"])
    assert ok.mean() > 0.9 and np.median(np.abs(small["depth"] - fine["depth"])[ok]) < 0.2


# ------------------------------------------------------------------- bad input found by probing (issue 14)

@pytest.mark.parametrize("args, message", [
    (["--tile", -5], "--tile -5: map tiles must be 64..8192 px"),
    (["--tile", 0], "--tile 0: map tiles must be 64..8192 px"),
    (["--tile", 7], "--tile 7: map tiles must be 64..8192 px"),
    (["--tile", 100000], "--tile 100000"),
    (["--el", 0], "elevation must be > 0"),
    (["--el", "nan"], "elevation must be > 0"),
    (["--az", "inf"], "finite"),
    (["--res", 0], "--res 0.0: map resolution must be positive"),
    (["--res", "nan"], "map resolution must be positive"),
    # NaN and inf angles and altitude, found by probing (issue 8): each one a traceback
    (["--alt", "nan"], "--alt nan: must be a finite number"),
    (["--alt", "inf"], "--alt inf: must be a finite number"),
    (["--yaw", "inf"], "--yaw inf: must be a finite number"),
    (["--yaw", "nan"], "--yaw nan: must be a finite number"),
    (["--pitch", "nan"], "--pitch nan: must be a finite number"),
    (["--roll", "-inf"], "--roll -inf: must be a finite number"),
    (["--xy", "nan,0"], "--xy nan,0.0: the camera position must be finite"),  # no numpy warning line first
    (["--region", "nan,0,10,10"], "need xmin < xmax"),
])
def test_tile_and_sun_are_range_checked(render_cli, tiny_site, tmp_path, no_blender, args, message):
    base = {"--el": 10, "--az": 0}
    for k, v in zip(args[::2], args[1::2], strict=True):
        base[k] = v
    res = render_cli(*[x for kv in base.items() for x in kv], "--site", tiny_site.folder, "--out", tmp_path / "out")
    assert res.exit_code == 2, res.output
    assert message in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "out").exists()



@pytest.mark.parametrize("case", ["out is a file", "out under a file", "read-only"])
def test_unwritable_out_fails_before_the_render(render_cli, tiny_site, tmp_path, no_blender, monkeypatch, case):
    import os

    (tmp_path / "afile").write_text("x")
    (tmp_path / "ro").mkdir()
    out = {"out is a file": tmp_path / "afile", "out under a file": tmp_path / "afile" / "out",
           "read-only": tmp_path / "ro" / "out"}[case]
    if case == "read-only":  # root ignores permission bits: stand in for a read-only folder
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, **k: str(p) != str(tmp_path / "ro") and real(p, mode, **k))
    for args in (["--el", 10, "--az", 0, "--site", tiny_site.folder], ["dataset", "--site", tiny_site.folder]):
        res = render_cli(*args, "--out", out)
        assert res.exit_code == 2, res.output
        assert "--out" in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert (tmp_path / "afile").read_text() == "x" and list((tmp_path / "ro").iterdir()) == []


def test_an_interrupted_single_render_does_not_promise_a_resume(render_cli, tiny_site, tmp_path, monkeypatch):
    import mbl.commands.render as cmd

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cmd, "render", interrupted)
    res = render_cli("--el", 10, "--az", 0, "--site", tiny_site.folder, "--out", tmp_path / "out")
    assert res.exit_code == 130
    assert "resume" not in res.output.replace("`render dataset` resumes", "") and "starts over" in res.output
