"""`mbl.localize` and `mars-mbl localize` on a synthetic site: accuracy, outputs, failures and the cache
(bad input and faults: test_localize_inputs.py; `--config`: test_localize_config.py). The query is made without Blender
(`synthetic_query`); the localizer sees only the products (ortho + product DTM).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from synthetic_query import rotation_error_deg
from typer.testing import CliRunner

from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from martian_cli.frames import MARTIAN_CAMERA, Grid, MarsCRS, camera_from_dict, rotation_from_ypr
from martian_cli.geotiff import read_grid, write_geotiff
from martian_cli.site import resample_to
from mbl.acceptance import threshold
from mbl.cache import FeatureCache
from mbl.cli import app
from mbl.localize import LocalizeConfig, localize
from mbl.localize.pose import select_confident
from mbl.localize.query import prepare_query, query_valid_mask
from mbl.matchers import Matcher, Matches, make_matcher
from mbl.search import Window

runner = CliRunner()



def assert_localized(result, scene, tol_m=2.0, tol_deg=1.0):
    assert result["status"] == "ok", result.get("reason")
    assert np.linalg.norm(np.array(result["center_world"]) - scene.C) < tol_m
    assert rotation_error_deg(result["R_world_from_cam"], scene.R) < tol_deg


def test_sift_localizes_a_synthetic_query(scene):
    r = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift")
    assert_localized(r, scene)
    assert r["matcher"] == "sift" and r["weights"] is None
    assert r["num_inliers"] >= 12 and r["num_matches"] >= r["num_inliers"] and r["reprojection_rms_px"] < 1.5
    lat, lon = MarsCRS.from_dict(r["crs"]).to_latlon(*r["center_world"][:2])
    assert (r["lat"], r["lon"]) == pytest.approx((float(lat), float(lon)))
    assert abs(r["lat"] - 18.4) < 0.01 and abs(r["lon"] - 77.45) < 0.01  # the site's centre
    assert r["windows"]["matched"] >= 1 and r["windows_used"]
    assert set(r["runtime_s"]) >= {"load", "query", "map_windows", "match", "pnp", "total"}


def test_a_tilt_prior_gives_pnp_the_gravity_direction(scene, tmp_path):
    """The scene's camera is pitched 4 and rolled -3 deg: with that attitude from the IMU, the pose agrees
    with it, the result records it and the acceptance uses the +tilt thresholds."""
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm),
                              "--matcher", "sift", "--tilt-prior", "4,-3", "--tilt-sigma", "0.2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert_localized(r, scene)
    assert r["tilt_prior_deg"] == [4.0, -3.0] and r["config"]["tilt_prior_sigma_deg"] == 0.2
    assert abs(r["evidence"]["tilt_deg"] - float(np.degrees(np.arccos(-scene.R[2, 2])))) < 0.3
    assert r["acceptance"] == {"calibrated_as": "sift+tilt", "level": "default",
                               "threshold": round(threshold("default", "sift+tilt"), 4)}
    plain = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift")
    assert plain["tilt_prior_deg"] is None and plain["acceptance"]["calibrated_as"] == "sift"


def test_dtm_sigma_widens_the_covariance_and_an_uncertain_fix_is_refused(scene, tmp_path):
    """--dtm-sigma carries the DTM's error into the covariance: a good DTM keeps the fix, a DTM said to be
    metres off makes the same 6-DoF fix too uncertain to mark ok; a bad value is one line, exit 2."""
    def run(*extra):
        out = tmp_path / "pose.json"
        res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm),
                                  "--matcher", "sift", *extra, "--out", str(out)])
        assert res.exit_code == 0, res.output
        return json.loads(out.read_text())

    plain, good, bad = run(), run("--dtm-sigma", "0.1"), run("--dtm-sigma", "5")
    assert plain["status"] == good["status"] == "ok" and plain["config"]["dtm_sigma_m"] == 0.0
    assert good["evidence"]["position_sigma_m"] > plain["evidence"]["position_sigma_m"]
    assert good["position_covariance_m2"][2][2] > 0.1**2  # the camera rises and falls with the ground
    assert bad["status"] == "failed" and bad["reason"].startswith("uncertain pose")
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm-sigma", "-1"])
    assert res.exit_code == 2 and "--dtm-sigma -1.0: the DTM's vertical error" in res.output


def test_a_16_bit_map_holding_8_bit_values_localizes(scene, tmp_path):
    """A map widened to 16 bits (gdal_translate -ot UInt16) and no sidecar to say so: scaled by what its
    values fill, not by 65535 (which left every window black: "skipped for shadow")."""
    from martian_cli.geotiff import read_geotiff

    m = read_geotiff(scene.map)
    wide = write_geotiff(tmp_path / "map16.tif", m.data.astype(np.uint16), m.grid)
    assert_localized(localize(scene.query, wide, dtm=scene.dtm, matcher="sift"), scene)


@pytest.mark.parametrize("prior", [(-4.0, 3.0), (-3.0, 4.0), (-3.0, -4.0)])
def test_an_attitude_prior_the_image_contradicts_is_refused(scene, prior):
    """The camera is at pitch, roll = 4, -3: the signs flipped, the two swapped, or both: the prior's pose
    explains half the matches the image's own does, so it is not a fix; the reason says what to check.
    The right prior stays ok."""
    r = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift", tilt_prior_deg=prior)
    assert r["status"] == "failed" and r["reason"].startswith("attitude prior contradicted")
    assert "--tilt-prior" in r["reason"] and "center_world" not in r
    ev = r["evidence"]
    assert ev["inliers_without_attitude"] >= 1.5 * ev["num_inliers"] and ev["attitude_disagreement_deg"] > 5
    right = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift", tilt_prior_deg=(4.0, -3.0))
    assert right["status"] == "ok" and right["evidence"]["attitude_disagreement_deg"] < 1.0


@pytest.mark.parametrize("yaw", [20.0, -135.0, 90.0])
def test_yaw_prior_turns_the_query_north_up(yaw):
    """Seen by a nadir camera of heading `yaw`, north points straight up in the prepared query."""
    cam, R, C = MARTIAN_CAMERA, rotation_from_ypr(yaw), np.array([0.0, 0.0, 50.0])
    uv, _ = cam.project(R, C, np.array([[3.0, -2.0, 0.0], [3.0, 8.0, 0.0]]))  # a point and one 10 m north
    img, A = prepare_query(np.zeros((cam.height, cam.width), np.uint8), 640, yaw_deg=yaw)
    d = np.diff(uv @ A[:2, :2].T + A[:2, 2], axis=0)[0]
    assert d[1] < 0 and abs(np.degrees(np.arctan2(d[0], -d[1]))) < 0.1
    assert max(img.shape) >= 640  # the turned canvas keeps the scale: it grows past the long side
    corners = np.array([[0, 0], [639, 0], [0, 479], [639, 479]], float) @ A[:2, :2].T + A[:2, 2]
    assert (corners >= -0.5).all() and (corners[:, 0] <= img.shape[1] - 0.5).all()  # nothing cut off
    assert (corners[:, 1] <= img.shape[0] - 0.5).all()


def test_a_turned_query_keeps_the_scale_of_an_unturned_one():
    """At 45 deg the rotated canvas is 1.41x larger; the query is scaled as an unrotated one of its size
    (long_side / max(h, w)), not shrunk to fit the canvas into long_side (0.81x)."""
    image = np.full((960, 1280), 100, np.uint8)
    plain, A0 = prepare_query(image, 640)
    turned, A = prepare_query(image, 640, yaw_deg=45.0)
    assert plain.shape == (480, 640)
    np.testing.assert_allclose(np.linalg.svd(A[:2, :2], compute_uv=False), [0.5, 0.5], atol=2e-3)
    np.testing.assert_allclose(np.linalg.svd(A0[:2, :2], compute_uv=False), [0.5, 0.5], atol=1e-9)
    assert 780 <= max(turned.shape) <= 800  # (1280 + 960) / sqrt(2) / 2 = 792
    pts = np.array([[0, 0], [1279, 0], [0, 959], [1279, 959], [640.2, 480.7]])
    back = (pts @ A[:2, :2].T + A[:2, 2]) @ np.linalg.inv(A)[:2, :2].T + np.linalg.inv(A)[:2, 2]
    np.testing.assert_allclose(back, pts, atol=1e-9)  # the affine's round trip
    q = pts @ A[:2, :2].T + A[:2, 2]
    assert (q >= -0.5).all() and (q[:, 0] <= turned.shape[1] - 0.5).all() and (q[:, 1] <= turned.shape[0] - 0.5).all()
    for yaw in (90.0, 180.0, -90.0):  # a quarter turn fills its canvas: nothing is masked, no extra row
        img, A = prepare_query(np.ones((481, 643), np.uint8), 640, yaw_deg=yaw)
        assert max(img.shape) == 640 and query_valid_mask((481, 643), A, img.shape).all()


class _EveryPixelMatcher(Matcher):
    """Matches a grid over the whole prepared query (the black corners of a turned one included) to
    random window pixels, all at confidence 1."""

    name = "every-pixel"

    def encode_query(self, image):
        h, w = image.shape
        u, v = np.meshgrid(np.arange(0.0, w, 3.0), np.arange(0.0, h, 3.0))
        return {"kpts": np.stack([u.ravel(), v.ravel()], 1)}

    def encode_window(self, image, depth_norm=None):
        return {"size": np.array(image.shape)}

    def match_features(self, query, window):
        n, (h, w) = len(query["kpts"]), window["size"]
        kw = np.random.default_rng(0).uniform([0, 0], [w - 1, h - 1], (n, 2))
        return Matches(query["kpts"], kw, np.ones(n))


def test_no_match_survives_from_the_black_corners_of_a_turned_query(scene, monkeypatch):
    """What reaches PnP lies inside the turned image, a few pixels clear of its edge with the black
    corners (where a matcher sees the edge, not the ground)."""
    seen = {}

    def capture(pts, uv, *args, **kwargs):
        seen["uv"] = uv
        raise RuntimeError("captured")

    monkeypatch.setattr(sys.modules["mbl.localize.pose"], "solve_pnp", capture)  # the stage, not mbl.localize()
    cfg = LocalizeConfig(search_size_m=40.0, window_width_m=64.0, top_k_per_window=10**6, min_matches=1)
    with pytest.raises(RuntimeError, match="captured"):
        localize(scene.query, scene.map, dtm=scene.dtm, matcher=_EveryPixelMatcher(), config=cfg,
                 prior=tuple(float(v) for v in scene.prior.split(",")), yaw_prior_deg=45.0)
    uv, cam = seen["uv"], scene.cam
    assert len(uv) > 10000  # the inside is kept
    inset = np.minimum.reduce([uv[:, 0] + 0.5, uv[:, 1] + 0.5, cam.width - 0.5 - uv[:, 0],
                               cam.height - 0.5 - uv[:, 1]])  # original pixels = prepared ones (scale 1)
    assert inset.min() >= 2.0, inset.min()


def test_cli_writes_pose_picture_and_cache_and_reuses_it(scene, tmp_path):
    out, viz, cache = tmp_path / "pose.json", tmp_path / "m.png", tmp_path / "cache"
    args = ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm), "--matcher", "sift",
            "--prior", scene.prior, "--search-size", "200", "--yaw-prior", "20", "--out", str(out),
            "--viz", str(viz), "--cache", str(cache)]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    pose = json.loads(out.read_text())
    assert_localized(pose, scene)
    assert pose["yaw_prior_deg"] == 20.0 and pose["prior"] == [float(v) for v in scene.prior.split(",")]
    assert cv2.imread(str(viz)).shape[1] > 640
    assert list(cache.glob("*/*.npz")) and list(cache.glob("*/key.json"))
    second = runner.invoke(app, args)
    assert second.exit_code == 0, second.output
    again = json.loads(out.read_text())
    assert again["center_world"] == pose["center_world"]  # cached window features: the same answer


def test_map_depth_sibling_gives_the_elevation(scene, tmp_path):
    """A rendered map's layout: maps/NAME.tif, NAME_depth.tif (z_top - DTM) and NAME.json with z_top."""
    ortho = scene.site.ortho()
    z_top = float(np.ceil(np.nanmax(scene.site.dtm().data) + 1.0))
    write_geotiff(tmp_path / "m.tif", ortho.data, ortho.grid)
    write_geotiff(tmp_path / "m_depth.tif", z_top - resample_to(scene.site.dtm(), ortho.grid), ortho.grid)
    write_json(tmp_path / "m.json", {"z_top": z_top})
    r = localize(scene.query, tmp_path / "m.tif", matcher="sift")
    assert r["elevation"].startswith("depth:")
    assert_localized(r, scene)


@pytest.mark.parametrize("value, reason", [(0, "all shadow"), (128, "featureless")])
def test_blank_query_fails_with_a_reason(scene, tmp_path, value, reason):
    q = tmp_path / "black.png"
    cv2.imwrite(str(q), np.full((480, 640), value, np.uint8))
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(q), "--map", str(scene.map), "--dtm", str(scene.dtm),
                              "--camera", str(scene.folder / "q.json"), "--matcher", "sift", "--out", str(out)])
    assert res.exit_code == 0, res.output
    pose = json.loads(out.read_text())
    assert pose["status"] == "failed" and reason in pose["reason"] and "center_world" not in pose


@pytest.mark.parametrize("query_sun, hinted", [((10.0, 90.0), True), ((38.0, 265.0), False)])
def test_a_failure_under_a_moved_sun_suggests_relighting(scene, tmp_path, query_sun, hinted):
    """Both suns known from the metadata and far apart: the failed run says so and what to try."""
    ortho = scene.site.ortho()
    write_geotiff(tmp_path / "m.tif", ortho.data, ortho.grid)
    write_json(tmp_path / "m.json", {"sun": {"elevation_deg": 40.0, "azimuth_deg": 270.0}})
    q = tmp_path / "grey.png"
    cv2.imwrite(str(q), np.full((480, 640), 128, np.uint8))
    meta = json.loads((scene.folder / "q.json").read_text())
    write_json(tmp_path / "grey.json", {**meta, "sun": {"elevation_deg": query_sun[0], "azimuth_deg": query_sun[1]}})
    res = runner.invoke(app, ["localize", str(q), "--map", str(tmp_path / "m.tif"), "--dtm", str(scene.dtm),
                              "--matcher", "sift", "--out", str(tmp_path / "pose.json")])
    assert res.exit_code == 0, res.output
    assert "failed:" in res.output
    if hinted:
        assert "hint: the map's sun (EL 40, AZ 270) and the flight's (EL 10, AZ 90)" in res.output
        assert "--relight --matcher loftr" in res.output and "--tilt-prior" in res.output
    else:
        assert "hint" not in res.output


@pytest.mark.parametrize("site_json", ["imported", "damaged"])
def test_a_failure_on_a_site_ortho_without_a_readable_sun_is_a_result_without_a_hint(scene, tmp_path, site_json):
    """Found by probing: on an imported site's ortho (its site.json lists its products, with no sun) or beside
    a damaged site.json, the moved-sun hint crashed after the failed pose was written (exit 1)."""
    ortho = scene.site.ortho()
    write_geotiff(tmp_path / "ortho.tif", ortho.data, ortho.grid)
    if site_json == "imported":
        write_json(tmp_path / "site.json", {"name": "imp", "provenance": {"source": "import", "products": [
            {"role": "dtm", "path": "/data/dtm.tif"}, {"role": "ortho", "path": "/data/ortho.tif"}]}})
    else:
        (tmp_path / "site.json").write_text("{")
    q = tmp_path / "grey.png"
    cv2.imwrite(str(q), np.full((480, 640), 128, np.uint8))
    meta = json.loads((scene.folder / "q.json").read_text())
    write_json(tmp_path / "grey.json", {**meta, "sun": {"elevation_deg": 10.0, "azimuth_deg": 90.0}})
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(q), "--map", str(tmp_path / "ortho.tif"), "--dtm", str(scene.dtm),
                              "--matcher", "sift", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "failed:" in res.output and "hint" not in res.output
    assert json.loads(out.read_text())["status"] == "failed"


@pytest.mark.parametrize("yaw_prior, matcher, hinted", [(None, "disk-lg", True), ("20", "disk-lg", False),
                                                         (None, "sift", False)])
def test_a_failed_upright_matcher_without_a_heading_suggests_the_yaw_prior(scene, tmp_path, monkeypatch,
                                                                          yaw_prior, matcher, hinted):
    """The learned matchers expect the query north-up: a failure without --yaw-prior says so (the scene's
    heading is 20 deg; the failure is forced at PnP, after the windows were matched)."""
    from mbl.geometry import PnPResult

    pose_mod = sys.modules["mbl.localize.pose"]  # `mbl.localize` the attribute is the function
    monkeypatch.setattr(pose_mod, "free_pose", lambda *a, **k: PnPResult(False, "RANSAC-PnP found only 3 inliers"))
    args = ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm), "--matcher", matcher,
            "--out", str(tmp_path / "pose.json")] + ([] if yaw_prior is None else ["--yaw-prior", yaw_prior])
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "failed: RANSAC-PnP found only 3" in res.output, res.output
    assert ("--yaw-prior DEG" in res.output) == hinted, res.output


def test_windows_without_elevation_are_skipped(scene, tmp_path):
    g = read_grid(scene.dtm)
    holes = write_geotiff(tmp_path / "holes.tif", np.full(g.shape, np.nan, np.float32), g)
    r = localize(scene.query, scene.map, dtm=holes, matcher="sift")
    assert r["status"] == "failed" and "no usable map window" in r["reason"]
    assert r["windows"]["skipped_invalid_elevation"] == r["windows"]["total"] >= 1
    # the reason says what to check and which setting allows more
    assert "cover the search area" in r["reason"] and "max_invalid_elevation" in r["reason"]
    assert "shadow" not in r["reason"]


def test_shadowed_windows_are_skipped(scene, tmp_path):
    ortho = scene.site.ortho()
    dark = write_geotiff(tmp_path / "dark.tif", np.full(ortho.data.shape, 3, np.uint8), ortho.grid)
    r = localize(scene.query, dark, dtm=scene.dtm, matcher="sift")
    assert r["status"] == "failed" and r["windows"]["skipped_shadow"] == r["windows"]["total"]


def test_learned_matcher_cached_batched_path_equals_the_per_pair_path(scene, tmp_path):
    """The speed-ups (query once, windows batched, map side cached) change no match."""
    from test_matchers import tiny_checkpoint

    m = make_matcher("geoloftr", weights=str(tiny_checkpoint(tmp_path / "g.pt", "geoloftr")))
    small = {"resize_long_side": 160}  # small images: a random tiny model, quickly
    cache = FeatureCache(tmp_path / "cache")
    runs = [localize(scene.query, scene.map, dtm=scene.dtm, matcher=m, config=LocalizeConfig(per_pair=True, **small)),
            localize(scene.query, scene.map, dtm=scene.dtm, matcher=m, cache=cache, config=LocalizeConfig(**small)),
            localize(scene.query, scene.map, dtm=scene.dtm, matcher=m, cache=cache, config=LocalizeConfig(**small))]
    assert cache.hits == runs[0]["windows"]["total"] >= 2  # the third run read every window from the cache
    assert runs[0]["num_candidates"] > 0
    for r in runs[1:]:
        for key in ("status", "num_candidates", "num_matches", "num_inliers", "windows_used", "conf_threshold_used"):
            assert r[key] == runs[0][key], key
    assert runs[0]["matcher"] == "geoloftr" and runs[0]["weights"] == str(tmp_path / "g.pt")


@pytest.mark.slow
def test_a_blender_render_is_localized_within_2m(tiny_site, tmp_path):
    """End to end on real renders: a Cycles map (its _depth.tif and json give the elevation) and a
    Cycles query under the same sun, localized by the default pipeline with SIFT."""
    from martian_cli.blender import RenderSettings
    from martian_cli.frames import PinholeCamera
    from martian_cli.render import MapRequest, ObservationRequest, render

    cx, cy = read_grid(tiny_site.path("ortho")).center
    cam = PinholeCamera.from_lens(320, 240, 32.0, 80.0)  # the MARTIAN field of view at half the pixels
    render(tmp_path, site=tiny_site.folder, sun={"el": 40.0, "az": 135.0}, settings=RenderSettings(samples=4),
           map_request=MapRequest(name="m", region=(cx - 48.0, cy - 48.0, cx + 48.0, cy + 48.0)),
           observation=ObservationRequest(id="q", altitude_agl=25.0, yaw=10.0, camera=cam), show_progress=False)
    truth = json.loads((tmp_path / "queries" / "q.json").read_text())
    r = localize(tmp_path / "queries" / "q.png", tmp_path / "maps" / "m.tif", matcher="sift")
    assert r["status"] == "ok", r.get("reason")
    assert r["elevation"].startswith("depth:")
    assert np.linalg.norm(np.array(r["center_world"]) - truth["center_world"]) < 2.0


# ---------------------------------------------------------------------------------- small parts


def test_confidence_threshold_relaxes_until_enough_matches():
    conf = np.r_[np.full(30, 0.97), np.full(50, 0.91), np.full(100, 0.5)]
    keep, t = select_confident(conf, 0.95, 0.05, 100)
    assert t == 0.5 and keep.sum() == 180
    keep, t = select_confident(conf, 0.95, 0.05, 20)
    assert t == 0.95 and keep.sum() == 30
    keep, t = select_confident(np.full(10, 0.01), 0.95, 0.05, 100)
    assert t == 0.0 and keep.all()  # never enough: keep everything


def test_camera_json_forms():
    cam = MARTIAN_CAMERA.to_dict()
    assert camera_from_dict(cam, "x") == MARTIAN_CAMERA
    assert camera_from_dict({"camera": cam, "sun": {}}, "x") == MARTIAN_CAMERA
    k = {"K": MARTIAN_CAMERA.K.tolist(), "width": 640, "height": 480}
    assert camera_from_dict(k, "x") == MARTIAN_CAMERA
    with pytest.raises(UserError, match="not supported"):
        camera_from_dict({**cam, "model": "fisheye"}, "x")
    with pytest.raises(UserError, match="lack cx, cy"):
        camera_from_dict({"width": 500, "height": 333, "fx": 300, "fy": 300}, "x")
    with pytest.raises(UserError, match="is this a map"):
        camera_from_dict({"camera": {"model": "orthographic", "width": 64, "height": 64}}, "x")


def test_feature_cache_keys_on_map_file_and_matcher(tmp_path):
    grid = Grid(0.0, 0.0, 0.25, 64, 64)
    path = write_geotiff(tmp_path / "m.tif", np.zeros((64, 64), np.uint8), grid)
    sift = make_matcher("sift")
    cache = FeatureCache(tmp_path / "c")
    ns = cache.namespace(path, sift, 640)
    w = Window(0, 0, 32, 24)
    feats = {"kpts": np.arange(6, dtype=np.float32).reshape(3, 2), "desc": np.ones((3, 128), np.float32)}
    assert cache.get(ns, w) is None
    cache.put(ns, w, feats)
    fresh = FeatureCache(tmp_path / "c")  # another process: from disk
    got = fresh.get(ns, w)
    assert got is not None and all(np.array_equal(got[k], feats[k]) for k in feats)
    assert fresh.namespace(path, sift, 512) != ns  # another resize: other features
    write_geotiff(path, np.ones((64, 64), np.uint8), grid)  # the map changed
    assert fresh.namespace(path, sift, 640) != ns


def test_feature_cache_memory_is_bounded():
    cache = FeatureCache(None, memory_bytes=3000)
    for i in range(5):
        cache.put("ns", Window(i, 0, 8, 8), {"a": np.zeros(250, np.float32)})  # 1000 bytes each
    assert cache.get("ns", Window(0, 0, 8, 8)) is None and cache.get("ns", Window(4, 0, 8, 8)) is not None


def test_windows_have_one_ground_size_at_any_map_resolution(scene, tmp_path, monkeypatch):
    """A map at twice the pixel size gets windows of half the pixels: the same ground, so the matchers see
    the scale they were trained at (1024 px windows on a 0.5 m/px map left Geo-LoFTR without an inlier)."""
    from martian_cli.geotiff import read_geotiff

    loc = sys.modules["mbl.localize"]  # the package (`mbl.localize` the attribute is the function)
    ortho = read_geotiff(scene.map)
    g = ortho.grid
    coarse = Grid(g.x0, g.y0, 2 * g.res, g.width // 2, g.height // 2, g.crs)
    write_geotiff(tmp_path / "coarse.tif", cv2.resize(ortho.data, (coarse.width, coarse.height),
                                                      interpolation=cv2.INTER_AREA), coarse)
    shapes, layout = [], loc.layout_windows
    monkeypatch.setattr(loc, "layout_windows", lambda grid, area, shape, overlap: shapes.append(
        shape[0] * grid.res) or layout(grid, area, shape, overlap))
    cfg = LocalizeConfig(window_width_m=48.0, search_size_m=40.0)
    prior = tuple(float(v) for v in scene.prior.split(","))
    for m in (scene.map, tmp_path / "coarse.tif"):
        res = localize(scene.query, m, dtm=scene.dtm, matcher="sift", config=cfg, prior=prior)
        assert res["status"] == "ok", res
    assert shapes == [48.0, 48.0]


def test_python_api_is_exported():
    import mbl

    assert callable(mbl.localize) and Path(mbl.__file__).parent.name == "mbl"
    assert LocalizeConfig().window_px(0.25) == 1024 and LocalizeConfig().search_size_m == 1000.0  # the paper's
