"""`mars-mbl localize` refusing bad input and faults: one line, exit 2, nothing written or half-written
(issue 14), on the synthetic site and query of conftest's `scene`."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from typer.testing import CliRunner

from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from martian_cli.frames import Grid, MarsCRS
from martian_cli.geotiff import Raster, read_grid, write_geotiff
from martian_cli.site import resample_to
from mbl.acceptance import FEATURES
from mbl.cache import FeatureCache
from mbl.cli import app
from mbl.localize import LocalizeConfig, localize
from mbl.matchers import make_matcher
from mbl.search import Window

runner = CliRunner()


# ------------------------------------------------------------------------------------ bad input


def _bad_inputs(scene, tmp):
    """name -> (CLI arguments after `localize`, text the one-line error must contain)."""
    q, m, d, cam = str(scene.query), str(scene.map), str(scene.dtm), str(scene.folder / "q.json")
    (tmp / "text.png").write_text("not an image")
    tifffile.imwrite(tmp / "plain.tif", np.zeros((64, 64), np.uint8))
    write_json(tmp / "nointr.json", {"model": "pinhole", "width": 640})
    write_json(tmp / "wrong_size.json", {**scene.cam.to_dict(), "width": 320})
    g = read_grid(scene.dtm)
    write_geotiff(tmp / "crs.tif", np.zeros(g.shape, np.float32),
                  Grid(g.x0, g.y0, g.res, g.width, g.height, MarsCRS(lat_ts_deg=-30.0)))
    write_geotiff(tmp / "far.tif", np.zeros((20, 20), np.float32), Grid(g.x0 + 5000, g.y0, 1.0, 20, 20, g.crs))
    cv2.imwrite(str(tmp / "small.png"), np.full((48, 48), 100, np.uint8))
    cv2.imwrite(str(tmp / "alone.png"), cv2.imread(q))  # no alone.json beside it
    write_json(tmp / "small.json", {"model": "pinhole", "width": 48, "height": 48, "fx": 20, "fy": 20,
                                    "cx": 23.5, "cy": 23.5})
    return {
        "missing query": ([str(tmp / "nope.png"), "--map", m, "--dtm", d], "no such query image"),
        "query folder": ([str(tmp), "--map", m, "--dtm", d], "is a folder; give the query image file"),
        "unreadable query": ([str(tmp / "text.png"), "--map", m, "--dtm", d, "--camera", cam], "not a readable image"),
        "missing map": ([q, "--map", str(tmp / "nope.tif"), "--dtm", d], "no such file"),
        "no georeferencing": ([q, "--map", str(tmp / "plain.tif"), "--dtm", d], "no georeferencing"),
        "no camera": ([str(tmp / "alone.png"), "--map", m, "--dtm", d], "pass --camera"),
        "no intrinsics": ([q, "--map", m, "--dtm", d, "--camera", str(tmp / "nointr.json")], "no camera intrinsics"),
        "camera size": ([q, "--map", m, "--dtm", d, "--camera", str(tmp / "wrong_size.json")], "the camera is 320x480"),
        "dtm crs": ([q, "--map", m, "--dtm", str(tmp / "crs.tif")], "another CRS"),
        "dtm coverage": ([q, "--map", m, "--dtm", str(tmp / "far.tif")], "does not cover"),
        "small query": ([str(tmp / "small.png"), "--map", m, "--dtm", d], "at least 64 px"),
        "prior outside": ([q, "--map", m, "--dtm", d, "--prior", "1e6,0"], "outside the map"),
        "prior syntax": ([q, "--map", m, "--dtm", d, "--prior", "1,2,3,4"], "expected 2 or 3"),
        "no elevation": ([q, "--map", m], "pass --dtm"),
        "unknown matcher": ([q, "--map", m, "--dtm", d, "--matcher", "orb"], "unknown matcher"),
        "tilt prior nan": ([q, "--map", m, "--dtm", d, "--tilt-prior", "nan,0"], "--tilt-prior nan,0: expected PITCH,ROLL"),
        "tilt prior up": ([q, "--map", m, "--dtm", d, "--tilt-prior", "95,0"], "within (-90, 90)"),
        "tilt prior count": ([q, "--map", m, "--dtm", d, "--tilt-prior", "1"], "expected 2 comma-separated"),
        "tilt sigma": ([q, "--map", m, "--dtm", d, "--tilt-prior", "0,0", "--tilt-sigma", "0"], "positive number"),
        "tilt sigma alone": ([q, "--map", m, "--dtm", d, "--tilt-sigma", "0.2"], "give the attitude too"),
        # found by probing: one of the two used to be ignored without a word
        "search size alone": ([q, "--map", m, "--dtm", d, "--search-size", "50"], "give --prior X,Y too"),
        "prior sigma alone": ([q, "--map", m, "--dtm", d, "--prior-sigma", "5,5"], "--prior-sigma sizes the search area"),
        "search size and sigma": ([q, "--map", m, "--dtm", d, "--prior", "0,0", "--prior-sigma", "1,1",
                                   "--search-size", "50"], "not both"),
        "relight, no sun": ([str(tmp / "alone.png"), "--map", m, "--dtm", d, "--relight", "--map-sun", "30,90",
                             "--camera", cam], "(there is no alone.json)"),
    }


BAD = ["missing query", "unreadable query", "missing map", "no georeferencing", "no camera", "no intrinsics",
       "camera size", "dtm crs", "dtm coverage", "small query", "prior outside", "prior syntax", "no elevation",
       "unknown matcher", "tilt prior nan", "tilt prior up", "tilt prior count", "tilt sigma",
       "tilt sigma alone", "search size alone", "prior sigma alone", "search size and sigma", "relight, no sun"]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_line_and_exit_2(scene, tmp_path, case):
    args, text = _bad_inputs(scene, tmp_path)[case]
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", *args, "--out", str(out)])
    assert res.exit_code == 2, res.output
    message = res.output.strip()
    assert "\n" not in message and "Traceback" not in message
    assert message.startswith("error:") and text in message, message
    assert not out.exists()  # nothing half-written


# ------------------------------------------------------------------------ outputs vs inputs (issue 14)


@pytest.fixture
def own_scene(scene, tmp_path):
    """Copies of the map (with a sidecar), DTM and query (with its sidecar): a test may try to overwrite them."""
    import shutil

    for name, src in (("map.tif", scene.map), ("dtm.tif", scene.dtm), ("q.png", scene.query),
                      ("q.json", scene.folder / "q.json")):
        shutil.copy(src, tmp_path / name)
    write_json(tmp_path / "map.json", {"note": "the map's sidecar"})
    return tmp_path


@pytest.mark.parametrize("target", ["map.tif", "map.json", "q.json", "q.png", "dtm.tif"])
def test_out_that_is_an_input_or_its_sidecar_is_refused(scene, own_scene, target):
    d = own_scene
    before = (d / target).read_bytes()
    res = runner.invoke(app, ["localize", str(d / "q.png"), "--map", str(d / "map.tif"), "--dtm", str(d / "dtm.tif"),
                              "--prior", scene.prior, "--search-size", "60", "--matcher", "sift",
                              "--out", str(d / target)])
    assert res.exit_code == 2, res.output
    message = res.output.strip()
    assert "\n" not in message and "--out" in message and "overwrite" in message, message
    assert (d / target).read_bytes() == before


def test_viz_that_is_the_out_or_an_input_is_refused(scene, own_scene):
    d = own_scene
    base = ["localize", str(d / "q.png"), "--map", str(d / "map.tif"), "--dtm", str(d / "dtm.tif")]
    res = runner.invoke(app, [*base, "--viz", str(d / "q.png")])
    assert res.exit_code == 2 and "--viz" in res.output and "overwrite" in res.output, res.output
    res = runner.invoke(app, [*base, "--out", str(d / "a.json"), "--viz", str(d / "a.json")])
    assert res.exit_code == 2 and "different paths" in res.output, res.output
    assert not (d / "a.json").exists()


@pytest.mark.parametrize("case", ["out folder", "out under a file", "viz folder", "read-only"])
def test_unwritable_out_or_viz_fails_before_the_work(scene, tmp_path, monkeypatch, case):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "ro").mkdir()
    opts = {"out folder": ["--out", str(tmp_path)],
            "out under a file": ["--out", str(tmp_path / "afile" / "pose.json")],
            "viz folder": ["--viz", str(tmp_path)],
            "read-only": ["--out", str(tmp_path / "ro" / "pose.json")]}[case]
    if case == "read-only":  # root ignores permission bits: stand in for a read-only folder
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, **k: Path(p) != tmp_path / "ro" and real(p, mode, **k))

    monkeypatch.setattr(sys.modules["mbl.localize"], "make_matcher", lambda *a, **k: pytest.fail("the work started before the check"))
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm), *opts])
    assert res.exit_code == 2, res.output
    message = res.output.strip()
    assert "\n" not in message and opts[0] in message, message
    assert not (tmp_path / "ro" / "pose.json").exists()


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_yaw_prior_is_refused(scene, value):
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm),
                              "--yaw-prior", value])
    assert res.exit_code == 2 and "--yaw-prior" in res.output and "finite" in res.output, res.output


@pytest.mark.parametrize("damaged", ["m.tif", "m_depth.tif"])
def test_a_truncated_map_or_depth_is_one_line_naming_the_file(scene, tmp_path, damaged):
    ortho = scene.site.ortho()
    z_top = float(np.ceil(np.nanmax(scene.site.dtm().data) + 1.0))
    write_geotiff(tmp_path / "m.tif", ortho.data, ortho.grid)
    write_geotiff(tmp_path / "m_depth.tif", z_top - resample_to(scene.site.dtm(), ortho.grid), ortho.grid)
    write_json(tmp_path / "m.json", {"z_top": z_top})
    raw = (tmp_path / damaged).read_bytes()
    (tmp_path / damaged).write_bytes(raw[:len(raw) // 2])
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(tmp_path / "m.tif"), "--matcher", "sift",
                              "--out", str(out)])
    assert res.exit_code == 2, res.output
    message = res.output.strip()
    assert "\n" not in message and str(tmp_path / damaged) in message and "truncated" in message, message
    assert not out.exists()


@pytest.mark.parametrize("damage", ["truncated", "empty", "not a zip"])
def test_a_damaged_feature_cache_entry_is_a_miss_and_is_rewritten(tmp_path, damage):
    grid = Grid(0.0, 0.0, 0.25, 64, 64)
    path = write_geotiff(tmp_path / "m.tif", np.zeros((64, 64), np.uint8), grid)
    cache = FeatureCache(tmp_path / "c")
    ns = cache.namespace(path, make_matcher("sift"), 640)
    w = Window(0, 0, 32, 24)
    feats = {"kpts": np.arange(600, dtype=np.float32).reshape(300, 2), "desc": np.ones((300, 128), np.float32)}
    cache.put(ns, w, feats)
    entry = next((tmp_path / "c" / ns).glob("*.npz"))
    raw = entry.read_bytes()
    entry.write_bytes({"truncated": raw[:len(raw) // 2], "empty": b"", "not a zip": b"hello" * 100}[damage])
    fresh = FeatureCache(tmp_path / "c")
    assert fresh.get(ns, w) is None and fresh.misses == 1
    fresh.put(ns, w, feats)
    got = FeatureCache(tmp_path / "c").get(ns, w)
    assert got is not None and np.array_equal(got["desc"], feats["desc"])


def test_a_damaged_relit_cache_entry_is_a_miss(tmp_path):
    grid = Grid(0.0, 0.0, 0.25, 64, 64)
    cache = FeatureCache(tmp_path / "c")
    key = {"map": "m", "n": 1}
    image = np.random.default_rng(0).random((64, 64)).astype(np.float32)
    cache.put_relit(key, image, grid)
    tif = next((tmp_path / "c" / "relit").glob("*.tif"))
    tif.write_bytes(tif.read_bytes()[:200])
    assert FeatureCache(tmp_path / "c").get_relit(key) is None
    cache = FeatureCache(tmp_path / "c")
    cache.put_relit(key, image, grid)
    assert np.array_equal(FeatureCache(tmp_path / "c").get_relit(key), image)


def test_an_8_bit_dtm_is_refused(scene, tmp_path):
    dtm = scene.site.dtm()
    write_geotiff(tmp_path / "dtm8.tif", np.clip(dtm.data - np.nanmin(dtm.data), 0, 255).astype(np.uint8), dtm.grid)
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(tmp_path / "dtm8.tif"),
                              "--out", str(out)])
    assert res.exit_code == 2 and "an 8-bit raster is an image, not an elevation model" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not out.exists()


@pytest.mark.parametrize("which", ["depth", "truth_depth"])
def test_a_maps_own_depth_as_dtm_is_refused(scene, own_scene, which):
    """A rendered map's depth (metres below its z_top, named in its sidecar) is the relief upside down."""
    d = own_scene
    depth = d / f"map_{which}.tif"
    dtm = scene.site.dtm()
    write_geotiff(depth, (np.nanmax(dtm.data) + 1.0 - dtm.data).astype(np.float32), dtm.grid)
    write_json(d / "map.json", {"image": "map.tif", which: depth.name})
    out = d / "pose.json"
    res = runner.invoke(app, ["localize", str(d / "q.png"), "--map", str(d / "map.tif"), "--dtm", str(depth),
                              "--out", str(out)])
    assert res.exit_code == 2 and f"is the {which.replace('_', ' ')} of the map map.tif" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not out.exists()


def test_a_cache_that_is_a_file_is_refused_before_the_work(scene, tmp_path):
    (tmp_path / "afile").write_text("x")
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm),
                              "--cache", str(tmp_path / "afile"), "--out", str(out)])
    assert res.exit_code == 2 and "--cache" in res.output and "give a folder" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not out.exists()


def test_unknown_acceptance_level_is_refused(scene):
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm),
                              "--accept", "loose"])
    assert res.exit_code == 2 and "--accept 'loose': choose one of strict, default, permissive" in res.output


def test_a_refused_pose_keeps_its_candidate_and_reason(scene, monkeypatch):
    cal = {"features": list(FEATURES), "model": {"coef": [0.0] * len(FEATURES), "intercept": 0.0},  # confidence 0.5 for all
           "levels": {"strict": {"*": 0.9}, "default": {"*": 0.4}, "permissive": {"*": 0.1}}}
    monkeypatch.setattr("mbl.acceptance.calibration", lambda *a: cal)
    ok = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift")
    strict = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift", config=LocalizeConfig(accept="strict"))
    assert ok["status"] == "ok" and ok["evidence"]["confidence"] == 0.5
    assert strict["status"] == "failed" and strict["reason"].startswith("low confidence 0.50 < 0.90 (strict)")
    assert np.allclose(strict["candidate_center_world"], ok["center_world"]) and "center_world" not in strict


def test_a_broken_camera_json_is_one_line(tmp_path):
    from mbl.localize.inputs import load_camera

    (tmp_path / "cam.json").write_text("{not json")
    with pytest.raises(UserError, match=r"cam.json: not valid JSON .*; pass a camera JSON"):
        load_camera(tmp_path / "cam.json", None)
    with pytest.raises(UserError, match="nope.json: no such file"):
        load_camera(tmp_path / "nope.json", None)


@pytest.mark.parametrize("cx, cy", [(1590.5, 119.5), (159.5, -40.0)])
def test_a_principal_point_off_the_image_is_refused(cx, cy):
    """Found by probing: cx 1590.5 for a 320 px image localized to "uncertain pose" instead of naming it."""
    from martian_cli.frames import camera_from_dict

    d = {"model": "pinhole", "width": 320, "height": 240, "fx": 128.0, "fy": 128.0, "cx": cx, "cy": cy}
    with pytest.raises(UserError, match=r"principal point .* lies off the 320x240 image"):
        camera_from_dict(d)
    camera_from_dict({**d, "cx": 159.5, "cy": 119.5})  # the image's centre is fine


# ------------------------------------------------------------------- a DTM against the map's own depth


class _Matching(Exception):
    """Raised where matching would start: the checks before it passed."""


def _scaled(raster, relief: float, offset: float = 0.0) -> np.ndarray:
    z = raster.data.astype(np.float32)
    med = np.nanmedian(z)
    return med + relief * (z - med) + offset


@pytest.mark.parametrize("relief, samples", [(1.0, None), (20.0, None), (1.0, 5000)])
def test_a_dtm_of_another_site_than_the_maps_depth_is_refused(scene, tmp_path, monkeypatch, relief, samples):
    """Found by probing: a rendered map with another site's DTM gave an ok pose 7.7 m off, confidence 0.9993.
    The map's own depth (z_top - depth) says so; the same site's other DTM (the true surface, smoother and
    noisier relative to it) 50 m higher agrees, on gentle relief and on 20 times rougher, and compared on
    every pixel or (`samples`) on a stride."""
    if samples is not None:
        monkeypatch.setattr(sys.modules["mbl.localize.inputs"], "DTM_COMPARE_SAMPLES", samples)
    ortho, dtm, truth = scene.site.ortho(), scene.site.dtm(), scene.site.read("truth_surface")
    z = resample_to(Raster(_scaled(dtm, relief), dtm.grid), ortho.grid)
    z_top = float(np.ceil(np.nanmax(z) + 1.0))
    write_geotiff(tmp_path / "m.tif", ortho.data, ortho.grid)
    write_geotiff(tmp_path / "m_depth.tif", z_top - z, ortho.grid)
    write_json(tmp_path / "m.json", {"z_top": z_top})
    write_geotiff(tmp_path / "other.tif", np.flipud(_scaled(dtm, relief)), dtm.grid)  # same relief, other shape
    write_geotiff(tmp_path / "same.tif", _scaled(truth, relief, offset=50.0), truth.grid)

    def matching(*a, **k):
        raise _Matching

    monkeypatch.setattr(sys.modules["mbl.localize"], "match_windows", matching)
    with pytest.raises(_Matching):
        localize(scene.query, tmp_path / "m.tif", dtm=tmp_path / "same.tif", matcher="sift")
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(tmp_path / "m.tif"), "--dtm",
                              str(tmp_path / "other.tif"), "--matcher", "sift", "--out", str(out)])
    assert res.exit_code == 2, res.output
    message = res.output.strip()
    assert "\n" not in message and f"--dtm {tmp_path / 'other.tif'} disagrees with the map's own depth" in message
    assert "drop --dtm to use the map's depth" in message and not out.exists()
