"""Ground-truth warps between a perspective query and an orthographic map window.

Geometry is checked on an analytic terrain (smooth hills and a steep ridge that hides ground from an
oblique camera): the query depth is ray-cast exactly, the window's true depth is the heightfield.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geoloftr import warp
from geoloftr.model import coarse_cell_pixels
from geoloftr.supervision import coarse_matches
from martian_cli.frames import PinholeCamera, rotation_from_ypr
from martian_cli.site import sample_pixels

ORIGIN = np.array([2500.0, 1.06e6, 50.0])  # window corner: world northings of a Mars site are ~1e6 m


def height(x, y):
    """Terrain elevation (m) at world x, y: rolling hills plus a 9 m ridge running north-south."""
    lx, ly = np.asarray(x) - ORIGIN[0], np.asarray(y) - ORIGIN[1]
    return (4.0 * np.sin(lx / 11.0) * np.cos(ly / 17.0) + 2.0 * np.sin((lx - 2.0 * ly) / 7.0)
            + 9.0 * np.exp(-(((lx - 50.0) / 4.0) ** 2)))


def raycast_depth(cam: PinholeCamera, R, C, uv, step=0.04, iters=40) -> np.ndarray:
    """Exact depth along the optical axis of the first terrain hit for pixels uv (N, 2)."""
    uv = np.asarray(uv, dtype=np.float64)
    d = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))], 1) @ R.T

    def above(t, dd):
        p = C + t[:, None] * dd
        return p[:, 2] - height(p[:, 0], p[:, 1])

    t = (C[2] - 12.0) / -d[:, 2]  # march down from z = 12, above every peak
    out = np.empty(len(uv))
    todo = np.arange(len(uv))
    while len(todo):
        nxt = t[todo] + step
        hit = above(nxt, d[todo]) <= 0
        idx, a, b = todo[hit], t[todo[hit]], nxt[hit]
        for _ in range(iters):  # bisect the first crossing
            mid = 0.5 * (a + b)
            below = above(mid, d[idx]) <= 0
            a, b = np.where(below, a, mid), np.where(below, mid, b)
        out[idx] = 0.5 * (a + b)
        t[todo[~hit]] = nxt[~hit]
        todo = todo[~hit]
    return out


def image_grid(w, h):
    vv, uu = np.mgrid[0:h, 0:w]
    return np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)


def make_sample(pitch=35.0, yaw=90.0, altitude=40.0, xy=(0.0, -30.0), res=0.5, size=(160, 120)):
    """One triplet's geometry built analytically: a query looking east over the ridge, and a window."""
    w, h = size
    cam = PinholeCamera(w, h, 80.0, 80.0, w / 2 - 0.5, h / 2 - 0.5)
    R = rotation_from_ypr(yaw, pitch, 0.0)
    C = ORIGIN + np.array([xy[0], xy[1], altitude - ORIGIN[2]])
    depth0 = raycast_depth(cam, R, C, image_grid(w, h)).reshape(h, w)
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    gx, gy = ORIGIN[0] + (cols + 0.5) * res, ORIGIN[1] - (rows + 0.5) * res
    sample = {"depth0": depth0.astype(np.float32), "K0": cam.K, "R_world_from_cam0": R,
              "center0": C - ORIGIN, "truth_depth1": (ORIGIN[2] - height(gx, gy)).astype(np.float32),
              "res1": np.array([res, res])}
    return sample, cam, R, C


@pytest.fixture(scope="module")
def scene():
    return make_sample()


def depth_spread(depth, uv):
    """Relative depth range over the 2 x 2 pixels around each point (inf outside)."""
    h, w = depth.shape
    c0, r0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (c0 >= 0) & (r0 >= 0) & (c0 < w - 1) & (r0 < h - 1)
    c0, r0 = np.clip(c0, 0, w - 2), np.clip(r0, 0, h - 2)
    n = np.stack([depth[r0, c0], depth[r0, c0 + 1], depth[r0 + 1, c0], depth[r0 + 1, c0 + 1]], 1)
    return np.where(ok, (n.max(1) - n.min(1)) / n.min(1), np.inf)


def window_points_world(sample, uv1):
    res = sample["res1"]
    x = ORIGIN[0] + (uv1[:, 0] + 0.5) * res[0]
    y = ORIGIN[1] - (uv1[:, 1] + 0.5) * res[1]
    return np.stack([x, y, height(x, y)], 1)


def test_batched_sampler_matches_site_sampler():
    rng = np.random.default_rng(0)
    img = rng.normal(size=(9, 13))
    img[4, 6] = np.nan
    uv = np.stack([rng.uniform(-1, 13, 500), rng.uniform(-1, 9, 500)], 1)
    uv[:3] = [[12, 8], [0, 0], [12, 0]]  # exact corners stay inside
    ours = warp.sample_pixels_batch(torch.from_numpy(img)[None], torch.from_numpy(uv)[None])[0].numpy()
    ref = sample_pixels(img, uv[:, 0], uv[:, 1])
    assert np.array_equal(np.isnan(ours), np.isnan(ref))
    np.testing.assert_allclose(ours[~np.isnan(ref)], ref[~np.isnan(ref)], atol=1e-12)


def test_query_to_window_lands_on_the_true_ground_point(scene):
    sample, cam, R, C = scene
    uv0 = image_grid(160, 120)[::7]
    uv1, valid = warp.warp_query_to_window(sample, uv0)
    pts = cam.backproject(R, C, uv0, sample["depth0"][uv0[:, 1].astype(int), uv0[:, 0].astype(int)])
    expect = np.stack([(pts[:, 0] - ORIGIN[0]) / 0.5 - 0.5, (ORIGIN[1] - pts[:, 1]) / 0.5 - 0.5], 1)
    v = valid.numpy()
    assert v.mean() > 0.3
    np.testing.assert_allclose(uv1.numpy()[v], expect[v], atol=1e-3)


def test_round_trip_query_window_query_within_half_pixel(scene):
    sample, *_ = scene
    rng = np.random.default_rng(1)
    uv0 = np.stack([rng.uniform(0, 159, 4000), rng.uniform(0, 119, 4000)], 1)
    uv1, ok1 = warp.warp_query_to_window(sample, uv0)
    back, ok2 = warp.warp_window_to_query(sample, uv1)
    both = (ok1 & ok2).numpy()
    err = np.linalg.norm(back.numpy() - uv0, axis=1)[both]
    inside = ok1.numpy()
    assert both.sum() > 0.95 * inside.sum() and inside.sum() > 1000
    assert np.percentile(err, 99.9) < 0.5, f"max round-trip error {err.max():.3f} px"


def test_occluded_window_points_are_rejected(scene):
    sample, cam, R, C = scene
    uv1 = image_grid(160, 120)
    uv0, valid = warp.warp_window_to_query(sample, uv1)
    P = window_points_world(sample, uv1)
    uv_true, z = cam.project(R, C, P)
    inside = (z > 0) & (uv_true[:, 0] >= 0) & (uv_true[:, 0] <= 159) & (uv_true[:, 1] >= 0) & (uv_true[:, 1] <= 119)
    seen = np.full(len(P), np.nan)
    seen[inside] = raycast_depth(cam, R, C, uv_true[inside])
    visible = inside & (np.abs(seen - z) <= 1e-3 * z)
    occluded = inside & ~visible
    v = valid.numpy()
    assert occluded.sum() > 0.03 * inside.sum(), "the scene must hide some ground for this test to mean anything"
    assert (v & visible).sum() / v.sum() > 0.99  # what we keep is visible
    # and we keep all that is, except within a pixel of a depth edge of the query (the crest seen
    # edge-on), where the sampled query depth cannot tell foreground from background
    smooth = visible & (depth_spread(sample["depth0"], uv_true) < 0.05)
    assert smooth.sum() > 0.9 * visible.sum()
    assert (v & smooth).sum() / smooth.sum() > 0.995
    np.testing.assert_allclose(uv0.numpy()[v & visible], uv_true[v & visible], atol=1e-3)


def test_coarse_matches_are_mutual_and_batch_consistent(scene):
    sample, *_ = scene
    i_ids, j_ids = coarse_matches(sample)
    assert len(i_ids) > 20
    grid0 = coarse_cell_pixels((15, 20), dtype=torch.float64)
    grid1 = coarse_cell_pixels((15, 20), dtype=torch.float64)
    uv1, _ = warp.warp_query_to_window(sample, grid0[i_ids])
    assert (np.abs(uv1.numpy() - grid1[j_ids].numpy()) <= 4.0 + 1e-6).all()  # lands in cell j
    uv0, _ = warp.warp_window_to_query(sample, grid1[j_ids])
    assert (np.abs(uv0.numpy() - grid0[i_ids].numpy()) <= 4.0 + 1e-6).all()  # and back in cell i
    assert len(set(i_ids.tolist())) == len(i_ids)

    other, *_ = make_sample(pitch=0.0, yaw=-20.0, altitude=70.0, xy=(40.0, -30.0))
    batch = {k: torch.stack([torch.as_tensor(np.asarray(a[k], dtype=np.float32)) for a in (sample, other)])
             for k in warp.GEOMETRY_KEYS}
    b_ids, bi, bj = coarse_matches(batch)
    i2, j2 = coarse_matches(other)
    assert torch.equal(bi[b_ids == 0], i_ids) and torch.equal(bj[b_ids == 0], j_ids)
    assert torch.equal(bi[b_ids == 1], i2) and torch.equal(bj[b_ids == 1], j2)


def test_no_depth_means_no_match(scene):
    sample, *_ = scene
    blind = dict(sample, depth0=np.full_like(sample["depth0"], np.nan))
    i_ids, _ = coarse_matches(blind)
    assert len(i_ids) == 0
    _, valid = warp.warp_window_to_query(blind, image_grid(160, 120)[::50])
    assert not valid.any()
