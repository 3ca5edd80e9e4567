"""Shading of height fields: Lambert / Lommel-Seeliger, cast shadows by ray marching, sky term."""

from __future__ import annotations

import math

import numpy as np
import pytest

from martian_cli.errors import UserError
from martian_cli.frames import sun_direction
from martian_cli.shading import cast_shadows, hillshade, shade

RES = 0.5


@pytest.fixture
def pillar():
    """A 10 m high one-pixel pillar in the middle of a flat 201x201 plane (0.5 m pixels)."""
    z = np.zeros((201, 201), np.float32)
    z[100, 100] = 10.0
    return z


@pytest.mark.parametrize("az", [0.0, 45.0, 90.0, 135.0, 200.0, 300.0, 17.0])
@pytest.mark.parametrize("el", [30.0, 55.0])
def test_pillar_shadow_points_away_from_the_sun_with_length_h_over_tan_el(pillar, el, az):
    mask = cast_shadows(pillar, RES, el, az)
    rows, cols = np.nonzero(mask)
    east = (cols - 100) * RES  # rows go south, columns go east
    north = (100 - rows) * RES
    length = 10.0 / math.tan(math.radians(el))
    assert np.hypot(east, north).max() == pytest.approx(length, abs=2 * RES)
    direction = math.degrees(math.atan2(east.mean(), north.mean())) % 360.0
    assert abs((direction - (az + 180.0) + 180.0) % 360.0 - 180.0) < 4.0
    # a digital line of shadow, one pixel per step along the major axis, over the whole length
    steps = length / RES * max(abs(math.sin(math.radians(az))), abs(math.cos(math.radians(az))))
    assert steps - 2 <= mask.sum() <= 1.5 * steps + 2
    assert not mask[100, 100]  # the pillar's top is lit


def test_box_shadow_length_and_side(tmp_path):
    z = np.zeros((120, 120), np.float32)
    z[50:60, 50:60] = 4.0  # 5 m box, 4 m high, 0.5 m pixels
    mask = cast_shadows(z, RES, 45.0, 90.0)  # sun in the east: the shadow falls west
    assert mask[:, :50].sum() > 0 and mask[:, 60:].sum() == 0
    west = np.nonzero(mask[55, :50])[0]
    assert (50 - west.min()) * RES == pytest.approx(4.0, abs=2 * RES)


def test_flat_plane_is_lit_at_sin_elevation():
    flat = np.full((32, 40), -2550.0, np.float32)
    for el, az in ((10.0, 0.0), (39.9, 275.0), (90.0, 123.0)):
        assert np.allclose(hillshade(flat, 0.25, el, az), math.sin(math.radians(el)), atol=1e-6)
        assert not cast_shadows(flat, 0.25, el, az).any()
        assert np.allclose(shade(flat, 0.25, el, az, sky=0.05), math.sin(math.radians(el)) + 0.05, atol=1e-6)
    ls = hillshade(flat, 0.25, 90.0, 0.0, model="lommel_seeliger")
    assert np.allclose(ls, 0.5, atol=1e-6)


def test_tilted_plane_matches_n_dot_s():
    rows, cols = np.mgrid[0:50, 0:60].astype(np.float32)
    res, slope_east = 1.0, 0.3  # rises to the east by 0.3 m per metre
    z = slope_east * cols * res
    normal = np.array([-slope_east, 0.0, 1.0]) / math.hypot(slope_east, 1.0)
    for el, az in ((30.0, 270.0), (30.0, 90.0), (60.0, 180.0)):
        expected = max(0.0, float(normal @ sun_direction(el, az)))
        assert np.allclose(hillshade(z, res, el, az), expected, atol=1e-5)
    # a slope steeper than the sun facing away from it: unlit and in its own shadow
    assert np.allclose(hillshade(z, res, 10.0, 90.0), 0.0)
    assert cast_shadows(z, res, 10.0, 90.0)[:, :-1].all()
    assert not cast_shadows(z, res, 30.0, 90.0).any()


def test_nan_elevation_is_nan_shading_and_never_a_shadow(pillar):
    z = pillar.copy()
    z[100, 80:90] = np.nan  # a hole in the pillar's shadow path (sun in the east)
    hs = hillshade(z, RES, 30.0, 90.0)
    assert np.isnan(hs[100, 80:90]).all() and np.isfinite(hs[0]).all()
    mask = cast_shadows(z, RES, 30.0, 90.0)
    assert not mask[100, 80:90].any()
    assert mask[100, 70:80].any()  # the shadow carries on past the hole


def test_large_grid_runs(tmp_path):
    rng = np.random.default_rng(0)
    z = np.cumsum(rng.standard_normal((2048, 2048), dtype=np.float32), axis=1) * 0.02
    s = shade(z, 0.25, 20.0, 130.0)
    assert s.shape == z.shape and s.dtype == np.float32 and 0.0 < (s == np.float32(0.05)).mean() < 1.0


def test_bad_sun_and_model_are_user_errors():
    z = np.zeros((8, 8), np.float32)
    with pytest.raises(UserError, match="above the horizon"):
        cast_shadows(z, 1.0, 0.0, 90.0)
    with pytest.raises(UserError, match="above the horizon"):
        hillshade(z, 1.0, -3.0, 90.0)
    with pytest.raises(UserError, match="unknown shading model"):
        hillshade(z, 1.0, 30.0, 90.0, model="phong")
    with pytest.raises(UserError, match="sky"):
        shade(z, 1.0, 30.0, 90.0, sky=1.5)
