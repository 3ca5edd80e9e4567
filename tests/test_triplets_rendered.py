"""Triplets of real Blender renders of the tiny site: ground-truth correspondences look alike, the
geometry round-trips, and `--relight` makes a map under the opposite sun look like the query."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_triplets import all_arrays, measured_overlap, patch_ncc, round_trip_errors

from geoloftr import triplets as tp
from geoloftr.supervision import coarse_matches
from martian_cli.frames import PinholeCamera

REAL_SUN, OTHER_SUN = (40.0, 180.0), (30.0, 0.0)  # the queries' and the second map's: opposite azimuths
REAL_ALT = (26.0, 31.0)  # 26-31 m with the MARTIAN lens: 0.41-0.48 m/px, where the 0.25 m surface is sharp


@pytest.fixture(scope="module")
def real_renders(tiny_site, tmp_path_factory):
    """Blender renders of the tiny site: a map under the queries' sun, one under the opposite sun,
    two rotated queries."""
    from martian_cli.blender import RenderSettings
    from martian_cli.render import SiteRenderer
    from martian_cli.render_files import write_map, write_observation
    from martian_cli.sun import Sun

    out = tmp_path_factory.mktemp("real")
    sun, settings = Sun(*REAL_SUN), RenderSettings(samples=8)
    cam = PinholeCamera.from_lens(160, 120, 32.0, 80.0)  # the MARTIAN lens on a 160x120 sensor
    r = SiteRenderer(tiny_site, settings)
    for name, s in (("map_el40_az180", sun), ("map_el30_az0", Sun(*OTHER_SUN))):
        write_map(out, name, r, s, r.render_map(s, r.map_grid()))
    cx, cy = r.surface.grid.center
    for i, (dx, dy, yaw) in enumerate([(8.0, -6.0, 250.0), (-10.0, 5.0, 100.0)]):
        # one scene per frame: reusing a scene across terrain rebuilds changed the shading of the
        # frames after it when this was written (reported on issue 3); ground truth is tested here
        r = SiteRenderer(tiny_site, settings)
        pose = r.pose(cx + dx, cy + dy, 28.0, yaw)
        write_observation(out, f"obs_{i}", r, sun, cam, pose, r.render_observation(sun, cam, pose))
    return out


def real_triplets_of(renders, out, sun_offsets: str, relight: bool = False):
    tp.make_triplets(renders, out, size=(160, 120), windows_per_query=2, min_overlap=0.3, altitude_range=REAL_ALT,
                     sun_offsets=sun_offsets, relight=relight, progress=False)
    return out


@pytest.fixture(scope="module")
def real_triplets(real_renders):
    """Triplets of the map under the queries' own sun."""
    return real_triplets_of(real_renders, real_renders / "triplets", "-1:1,0:1")


@pytest.mark.slow
def test_real_renders_patches_at_gt_correspondences_correlate(real_triplets):
    ds, arrays = all_arrays(real_triplets)
    assert len(ds) == 4
    rng = np.random.default_rng(5)
    for a in arrays:
        same, rand = patch_ncc(a, rng)
        assert np.median(same) > 0.8 and np.median(rand) < 0.3, (np.median(same), np.median(rand))


@pytest.mark.slow
def test_real_renders_round_trip_and_overlap(real_triplets):
    ds, arrays = all_arrays(real_triplets)
    rng = np.random.default_rng(6)
    for e, a in zip(ds.entries, arrays, strict=True):
        err, kept = round_trip_errors(a, rng)
        assert kept > 0.98 and np.percentile(err, 99.5) < 0.5
        assert abs(measured_overlap(a) - e["overlap"]) <= 0.02, e
        assert len(coarse_matches(a)[0]) > 40


@pytest.mark.slow
def test_relit_windows_look_like_the_query_under_an_opposite_sun(real_renders, tmp_path):
    """--relight: the map under the opposite sun, relit to each query's, matches the query better at
    ground-truth correspondences than the map as rendered; the geometry is unchanged."""
    plain = real_triplets_of(real_renders, tmp_path / "plain", "-20:0,170:180")
    relit = real_triplets_of(real_renders, tmp_path / "relit", "-20:0,170:180", relight=True)
    (ds_p, arr_p), (ds_r, arr_r) = all_arrays(plain), all_arrays(relit)
    assert [e["window"] for e in ds_p.entries] == [e["window"] for e in ds_r.entries]
    gain = []
    for a, b in zip(arr_p, arr_r, strict=True):
        for name in tp.ARRAY_NAMES:
            if name != "image1":
                np.testing.assert_array_equal(a[name], b[name])
        ncc_plain, _ = patch_ncc(a, np.random.default_rng(8))
        ncc_relit, _ = patch_ncc(b, np.random.default_rng(8))
        gain.append(np.median(ncc_relit) - np.median(ncc_plain))
    assert json.loads((relit / "manifest.json").read_text())["meta"]["relight"]["enabled"] is True
    assert min(gain) > 0.5, gain  # the shading of opposite suns anti-correlates: relit, it correlates
