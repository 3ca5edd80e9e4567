"""Blender scene (martian_cli.blender): small Cycles renders of analytic terrain in the local frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from martian_cli.blender import (
    BlenderScene,
    HeightField,
    RenderSettings,
    Texture,
    perspective_params,
    sun_rotation_euler,
)
from martian_cli.errors import UserError
from martian_cli.frames import PinholeCamera, rotation_from_ypr, sun_direction
from martian_cli.site import sample_pixels

SPACING = 0.5
N = 161  # lattice 80 m x 80 m centred on the origin


def surface(x, y):
    return 0.3 * x + 0.1 * y + 3.0 * np.sin(x / 7.0) * np.cos(y / 9.0)


@pytest.fixture(scope="module")
def lattice():
    xs = -40.0 + np.arange(N) * SPACING
    ys = 40.0 - np.arange(N) * SPACING
    X, Y = np.meshgrid(xs, ys)
    Z = surface(X, Y)
    Z[70:75, 100:105] = np.nan  # a no-data hole
    return X, Y, Z


@pytest.fixture(scope="module")
def scene(lattice):
    return _lattice_scene(lattice, samples=16)  # 16: marker centroid noise ~0.05 px


def _lattice_scene(lattice, samples: int) -> BlenderScene:
    """A scene of the lattice's terrain with a marker texel at (0, 0); the newest scene of the process."""
    X, Y, Z = lattice
    sc = BlenderScene(RenderSettings(samples=samples, device="cpu"))
    albedo = np.full(Z.shape, 0.05)
    albedo[80, 80] = 1.0  # a bright marker texel on the vertex at (0, 0)
    sc.set_terrain(HeightField(Z, -40.0, 40.0, SPACING),
                   Texture(albedo, -40.0 - SPACING / 2, 40.0 + SPACING / 2, SPACING))
    sc.set_sun(45.0, 135.0, 590.0)
    return sc


def test_ortho_depth_is_elevation_below_the_camera_plane(scene):
    w, h, res = 120, 96, 0.5
    f = scene.render_ortho(0.0, 0.0, 50.0, w, h, res, 200.0)
    assert f.radiance.shape == f.depth.shape == (h, w)
    px = (np.arange(w) + 0.5 - w / 2) * res
    py = -(np.arange(h) + 0.5 - h / 2) * res
    PX, PY = np.meshgrid(px, py)
    err = np.abs(f.depth - (50.0 - surface(PX, PY)))
    assert np.nanmax(err) < 0.01  # piecewise-linear mesh of a smooth surface: mm
    # the hole's centre (x = 11 m, y = 4 m) sees no surface: NaN, and black
    c, r = int((11.0 + 30.0) / res), int((24.0 - 4.0) / res)
    assert np.isnan(f.depth[r, c]) and f.radiance[r, c] == 0.0


def test_pinhole_depth_and_marker_follow_the_camera_model(scene, lattice):
    X, Y, Z = lattice
    cam = PinholeCamera.from_lens(160, 120, 32.0, 80.0)
    R = rotation_from_ypr(30.0, 15.0, 5.0)
    C = np.array([2.0, -3.0, 40.0])
    f = scene.render_pinhole(cam, R, C, 500.0)
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    pts = pts[np.isfinite(pts[:, 2])]
    uv, zc = cam.project(R, C, pts)
    inside = (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 2) & (uv[:, 1] > 1) & (uv[:, 1] < cam.height - 2)
    rendered = sample_pixels(f.depth, uv[inside, 0], uv[inside, 1])
    ok = np.isfinite(rendered)
    assert ok.sum() > 1000
    assert np.max(np.abs(rendered[ok] - zc[inside][ok])) < 0.05
    # the marker texel at (0, 0, z(0, 0)): brightness-weighted centroid vs its projection
    uv, _ = cam.project(R, C, np.array([[0.0, 0.0, surface(0.0, 0.0)]]))
    u, v = uv[0]
    u0, v0 = int(round(u)), int(round(v))
    win = f.radiance[v0 - 4:v0 + 5, u0 - 4:u0 + 5].astype(np.float64)
    wgt = np.clip(win - np.median(win) * 1.5, 0, None)
    vv, uu = np.mgrid[v0 - 4:v0 + 5, u0 - 4:u0 + 5]
    assert abs((wgt * uu).sum() / wgt.sum() - u) < 0.5
    assert abs((wgt * vv).sum() / wgt.sum() - v) < 0.5


def test_same_frame_twice_is_identical(scene):
    cam = PinholeCamera.from_lens(64, 48, 32.0, 80.0)
    R = rotation_from_ypr(10.0)
    a = scene.render_pinhole(cam, R, np.array([0.0, 0.0, 30.0]), 500.0)
    b = scene.render_pinhole(cam, R, np.array([0.0, 0.0, 30.0]), 500.0)
    assert np.array_equal(a.radiance, b.radiance)
    assert np.array_equal(a.depth, b.depth, equal_nan=True)


def test_sun_lamp_points_at_the_compass_sun():
    from mathutils import Euler  # bpy is imported by the fixtures above

    for el, az in [(10.0, 0.0), (35.0, 120.0), (80.0, 250.0)]:
        z = np.array(Euler(sun_rotation_euler(el, az), "XYZ").to_matrix().col[2])
        assert np.allclose(z, sun_direction(el, az), atol=1e-6)


def test_perspective_params_principal_point():
    cam = PinholeCamera(640, 480, 500.0, 500.0, 300.0, 250.0)
    p = perspective_params(cam)
    s = 640
    assert math.isclose(cam.width / 2 - 0.5 - p["shift_x"] * s, cam.cx)
    assert math.isclose(cam.height / 2 - 0.5 + p["shift_y"] * s, cam.cy)
    assert math.isclose(p["lens"] / p["sensor_width"] * s, cam.fx)
    with pytest.raises(UserError, match="square pixels"):
        perspective_params(PinholeCamera(640, 480, 500.0, 510.0, 319.5, 239.5))


@pytest.mark.parametrize("kwargs, message", [
    ({"engine": "eevee"}, "unknown engine"), ({"device": "tpu"}, "unknown device"),
    ({"samples": 0}, "at least 1"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(UserError, match=message):
        RenderSettings(**kwargs).check()


def test_flat_lambertian_radiance_matches_sun_plus_sky():
    sc = BlenderScene(RenderSettings(samples=8, device="cpu", sky_fraction=0.05))
    flat = np.zeros((41, 41))
    sc.set_terrain(HeightField(flat, -200.0, 200.0, 10.0), Texture(np.full((2, 2), 0.5), -200.0, 200.0, 200.0))
    el, e = 30.0, 590.0
    sc.set_sun(el, 200.0, e)
    f = sc.render_ortho(0.0, 0.0, 10.0, 32, 32, 1.0, 50.0)
    expected = 0.5 * e * (math.sin(math.radians(el)) + 0.05) / math.pi  # flat ground sees the whole sky
    assert abs(np.mean(f.radiance) / expected - 1.0) < 0.02
    assert np.allclose(f.depth, 10.0, atol=1e-3)


def test_workbench_preview_renders_texture_and_depth(lattice):
    X, Y, Z = lattice
    sc = BlenderScene(RenderSettings(engine="workbench"))
    albedo = np.where(X > 0, 0.8, 0.1)
    sc.set_terrain(HeightField(Z, -40.0, 40.0, SPACING), Texture(albedo, -40.25, 40.25, SPACING))
    sc.set_sun(45.0, 135.0, 590.0)
    f = sc.render_ortho(0.0, 0.0, 50.0, 40, 20, 1.0, 200.0)
    assert f.radiance[:, 25:].mean() > 2 * f.radiance[:, :15].mean()  # east half bright
    px = np.arange(40) + 0.5 - 20
    py = -(np.arange(20) + 0.5 - 10)
    PX, PY = np.meshgrid(px, py)
    assert np.nanmax(np.abs(f.depth - (50.0 - surface(PX, PY)))) < 0.01


def test_an_older_scene_refuses_to_render(scene):
    BlenderScene(RenderSettings(samples=1, device="cpu"))
    with pytest.raises(RuntimeError, match="replaced"):
        scene.set_sun(10.0, 0.0, 590.0)


def test_ctrl_c_during_a_frame_stops_at_its_end(lattice):
    """Blender swallows a KeyboardInterrupt raised inside its render callbacks; ours must surface."""
    scene = _lattice_scene(lattice, samples=1)  # its own: the tests above replaced the module's scene
    import os
    import signal

    import bpy

    def press_ctrl_c(*_):
        os.kill(os.getpid(), signal.SIGINT)

    outer = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal (a job may ignore it)
    bpy.app.handlers.render_pre.append(press_ctrl_c)
    try:
        with pytest.raises(KeyboardInterrupt):
            scene.render_ortho(0.0, 0.0, 50.0, 32, 32, 0.5, 200.0)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # Python's own handler is back
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a background job: Ctrl-C stays ignored
        assert scene.render_ortho(0.0, 0.0, 50.0, 32, 32, 0.5, 200.0).depth.shape == (32, 32)
    finally:
        bpy.app.handlers.render_pre.remove(press_ctrl_c)
        signal.signal(signal.SIGINT, outer)
    assert scene.render_ortho(0.0, 0.0, 50.0, 32, 32, 0.5, 200.0).depth.shape == (32, 32)
