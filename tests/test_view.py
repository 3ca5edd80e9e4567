"""The second look (`mbl.localize.view`): the map seen from a pose, matched again, refines a pose a few
metres off and finds nothing to agree with one far off; `localize` reports it and keeps the first pass's
verdict."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from martian_cli.geotiff import read_grid
from mbl.geometry import PnPResult, open_elevation
from mbl.localize import LocalizeConfig, localize
from mbl.localize.query import prepare
from mbl.localize.view import better, second_look
from mbl.localize.windows import map_intensity
from mbl.matchers import make_matcher
from mbl.search import PixelBox


@pytest.fixture(scope="module")
def looker(scene):
    """second_look on the scene's query with SIFT, from any pose."""
    cfg = LocalizeConfig()
    m = make_matcher("sift")
    cfg = cfg.for_matcher(m)
    grid = read_grid(scene.map)
    box = PixelBox(0, 0, grid.width, grid.height)
    elevation = open_elevation(scene.map, grid, grid.bounds, scene.dtm)
    image = cv2.imread(str(scene.query), cv2.IMREAD_GRAYSCALE)
    query = prepare(image, None, m, cfg)
    ground = float(scene.C[2] - 40.0)

    def look(R, C, **kw):
        pose = PnPResult(True, R_world_from_cam=np.asarray(R, float), center_world=np.asarray(C, float),
                         inliers=np.ones(20, bool))
        c = LocalizeConfig(**{**cfg.__dict__, **kw})
        return second_look(pose, ground, m, scene.map, None, box, grid, elevation, map_intensity(scene.map), query,
                           scene.cam, c, None)
    return look


def test_a_pose_a_few_metres_and_a_degree_off_is_refined(looker, scene):
    R_off = scene.R @ cv2.Rodrigues(np.radians([1.0, -0.7, 0.3]))[0]  # tilt traded against position, as PnP does
    view = looker(R_off, scene.C + np.array([2.0, -1.5, 0.8]))
    assert view.pnp is not None and view.pnp.ok
    assert np.linalg.norm(view.pnp.center_world - scene.C) < 0.3
    assert view.num_near >= 50 and int(view.pnp.inliers.sum()) >= 50
    first = PnPResult(True, inliers=np.ones(20, bool))
    assert better(first, view, 24) and not better(first, view, int(view.pnp.inliers.sum()) + 1)


@pytest.mark.parametrize("offset", [(40.0, 25.0, 0.0), (-20.0, 0.0, 0.0)])
def test_a_pose_far_off_finds_nothing_to_agree_with_it(looker, scene, offset):
    """Matches near where a wrong pose puts them are few and disagree: no pose, nothing replaced."""
    view = looker(scene.R, scene.C + np.array(offset))
    assert view.num_matches > 0 and view.num_near < 8
    assert view.pnp is None and not better(PnPResult(True, inliers=np.ones(20, bool)), view, 24)


def test_the_radius_keeps_only_matches_near_the_pose(looker, scene):
    view = looker(scene.R, scene.C + np.array([6.0, 0.0, 0.0]), view_radius_px=2.0)
    wide = looker(scene.R, scene.C + np.array([6.0, 0.0, 0.0]))
    assert view.num_near < wide.num_near


def test_localize_reports_the_second_look_and_it_can_be_turned_off(scene):
    r = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift")
    assert r["status"] == "ok"
    look = r["second_look"]
    assert look["num_matches"] >= look["num_near"] >= look["num_inliers"] > 0
    assert look["used"] == (look["num_inliers"] > max(r["num_inliers"], 23))
    assert "second_look" in r["runtime_s"]
    assert np.linalg.norm(np.array(r["center_world"]) - scene.C) < 0.5
    off = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift", config=LocalizeConfig(view_radius_px=0))
    assert "second_look" not in off and "second_look" not in off["runtime_s"]
    # the verdict is the first pass's: the same evidence, the same confidence
    assert off["evidence"] == r["evidence"]


def test_a_pose_the_second_look_cannot_find_again_is_refused(scene, monkeypatch):
    """The verdict's own test: where the map seen from the pose gives no pose, the pose is kept as a
    candidate, never as centre_world."""
    import sys

    from mbl.localize.view import View

    loc = sys.modules["mbl.localize"]
    monkeypatch.setattr(loc, "second_look", lambda *a, **k: View(None, 400, 3, np.zeros((0, 3)), np.zeros((0, 2))))
    r = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift")
    assert r["status"] == "failed" and "center_world" not in r
    assert r["reason"].startswith("the second look disagrees: of 400 matches") and "3 lie near" in r["reason"]
    assert np.linalg.norm(np.array(r["candidate_center_world"]) - scene.C) < 2.0
    assert r["second_look"]["used"] is False
    # a view that barely matched says nothing: the first pass's verdict stands
    monkeypatch.setattr(loc, "second_look", lambda *a, **k: View(None, 5, 3, np.zeros((0, 3)), np.zeros((0, 2))))
    r = localize(scene.query, scene.map, dtm=scene.dtm, matcher="sift")
    assert r["status"] == "ok" and r["second_look"]["used"] is False


@pytest.mark.parametrize("yaw", [0.0, 30.0, 200.0])
def test_the_views_up_heading_turns_a_sun_into_the_views_frame(yaw):
    """The view is in the prepared query's frame: a depth branch lit by the query's sun must see that sun
    turned by where the view's up points (the pose's heading, and the preparation's rotation)."""
    from types import SimpleNamespace

    from martian_cli.frames import MARTIAN_CAMERA, rotation_from_ypr
    from mbl.geometry import PnPResult
    from mbl.localize.view import view_up_heading_deg

    def off(a, b):  # degrees apart on the circle
        return abs((a - b + 180.0) % 360.0 - 180.0)

    pose = PnPResult(True, R_world_from_cam=rotation_from_ypr(yaw, 3.0), center_world=np.zeros(3))  # tilted
    as_taken = SimpleNamespace(A_inv=np.eye(3))
    assert off(view_up_heading_deg(pose, MARTIAN_CAMERA, as_taken), yaw) < 0.1
    turned = SimpleNamespace(A_inv=np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))  # up = the right
    assert off(view_up_heading_deg(pose, MARTIAN_CAMERA, turned), yaw + 90.0) < 0.1
