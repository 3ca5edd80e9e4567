"""Coarse and fine ground truth from triplet geometry, on synthetic triplets whose warp is known exactly.

A synthetic triplet: a textured flat plane (the map), a map window cut from it (orthographic, truth
depth constant), and a nadir perspective query at a known altitude, heading and position rendered by
sampling the map texture along each query ray. The query -> window warp is then a similarity that the
test computes independently of `geoloftr.warp`.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from geoloftr.config import get_config
from geoloftr.losses import fine_targets, loftr_loss
from geoloftr.model import GeoLoFTR, coarse_cell_pixels
from geoloftr.supervision import supervise
from martian_cli.frames import rotation_from_ypr

RES = 0.5  # metres per map pixel
Z_TOP = 20.0  # window depth of the plane below the map camera, metres


def map_texture(seed: int, size: int = 192) -> np.ndarray:
    """Smooth random texture with blobs of several sizes, 0..1 float32."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for sigma in (1.0, 3.0, 8.0):
        noise = rng.standard_normal((size, size)).astype(np.float32)
        tex += cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    tex -= tex.min()
    return tex / tex.max()


def synthetic_triplet(seed: int, size=(64, 64), window=(64, 64), yaw=None, scale=None, tex=None) -> dict:
    """One triplet (image0, image1, depth1 and the warp geometry of geoloftr.warp) with float32 tensors.

    size, window: (W, H) of query and window. The query sees the plane at `scale` map pixels per query
    pixel, rotated by `yaw` degrees, centred near the window centre.
    """
    rng = np.random.default_rng(seed)
    tex = map_texture(seed) if tex is None else tex
    (w0, h0), (w1, h1) = size, window
    yaw = rng.uniform(-30, 30) if yaw is None else yaw
    scale = rng.uniform(0.8, 1.25) if scale is None else scale
    ox, oy = rng.integers(8, tex.shape[1] - w1 - 8), rng.integers(8, tex.shape[0] - h1 - 8)  # window in texture
    f = 60.0
    alt = scale * RES * f  # metres above the plane for `scale` map px per query px
    # camera centre over a point near the window centre, in the window's local frame (warp.py)
    cu, cv = w1 / 2 + rng.uniform(-4, 4), h1 / 2 + rng.uniform(-4, 4)
    center = np.array([(cu + 0.5) * RES, -(cv + 0.5) * RES, -Z_TOP + alt])
    R = rotation_from_ypr(yaw)
    K = np.array([[f, 0, (w0 - 1) / 2], [0, f, (h0 - 1) / 2], [0, 0, 1.0]])
    uv0 = query_to_window_exact(K, R, center, *np.meshgrid(np.arange(w0), np.arange(h0)))
    image0 = cv2.remap(tex, (uv0[0] + ox).astype(np.float32), (uv0[1] + oy).astype(np.float32), cv2.INTER_LINEAR)
    image1 = tex[oy:oy + h1, ox:ox + w1]
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
    return {
        "image0": t(image0)[None],
        "image1": t(image1)[None],
        "depth1": torch.ones(1, h1, w1),  # normalised product depth of a flat plane
        "depth0": torch.full((h0, w0), float(alt)),
        "K0": t(K),
        "R_world_from_cam0": t(R),
        "center0": t(center),
        "truth_depth1": torch.full((h1, w1), Z_TOP),
        "res1": t([RES, RES]),
    }


def query_to_window_exact(K, R, center, u, v):
    """Query pixels -> window pixels by ray-plane intersection (independent of geoloftr.warp)."""
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], -1) @ R.T
    t = (-Z_TOP - center[2]) / rays[..., 2]
    pts = center + rays * t[..., None]
    return pts[..., 0] / RES - 0.5, -pts[..., 1] / RES - 0.5



@pytest.fixture(scope="module")
def batch():
    return default_collate([synthetic_triplet(s) for s in range(3)])


def test_coarse_pairs_follow_the_exact_warp(batch):
    gt = supervise(batch)
    b, i, j = gt["spv_b_ids"], gt["spv_i_ids"], gt["spv_j_ids"]
    assert len(b) > 3 * 20  # most of each 8x8 query grid lands in the window
    assert gt["conf_gt"].sum() == len(b) and set(b.tolist()) == {0, 1, 2}
    pts0 = coarse_cell_pixels((8, 8)).double()
    for k in range(3):
        sel = b == k
        K, R, c = (batch[n][k].double().numpy() for n in ("K0", "R_world_from_cam0", "center0"))
        u1, v1 = query_to_window_exact(K, R, c, pts0[i[sel], 0].numpy(), pts0[i[sel], 1].numpy())
        cells1 = coarse_cell_pixels((8, 8)).double()[j[sel]].numpy()
        # the matched window cell is the one nearest to the exact warp of the query cell
        assert np.abs(cells1[:, 0] - u1).max() <= 4.0 + 1e-6
        assert np.abs(cells1[:, 1] - v1).max() <= 4.0 + 1e-6
        np.testing.assert_allclose(gt["spv_w_pt0_i"][k, i[sel]].numpy(), np.stack([u1, v1], 1), atol=1e-3)


def test_pairs_are_one_to_one(batch):
    gt = supervise(batch)
    for k in range(3):
        sel = gt["spv_b_ids"] == k
        assert len(set(gt["spv_j_ids"][sel].tolist())) == int(sel.sum())  # mutual check: no window cell twice


def test_matched_pixels_look_alike(batch):
    """The ground truth connects the same ground: intensities at the pair agree far better than at random."""
    gt = supervise(batch)
    b, i = gt["spv_b_ids"], gt["spv_i_ids"]
    p0 = coarse_cell_pixels((8, 8))[i].long()
    w = gt["spv_w_pt0_i"][b, i]
    img1 = batch["image1"][:, 0]
    near = img1[b, w[:, 1].round().long().clamp(0, 63), w[:, 0].round().long().clamp(0, 63)]
    here = batch["image0"][b, 0, p0[:, 1], p0[:, 0]]
    shuffled = here[torch.randperm(len(here), generator=torch.Generator().manual_seed(0))]
    assert (here - near).abs().mean() < 0.3 * (shuffled - near).abs().mean()


def test_masked_padding_never_matches(batch):
    masked = dict(batch)
    masked["mask1"] = torch.ones(3, 64, 64, dtype=torch.bool)
    masked["mask1"][:, :, 32:] = False  # right half of every window is padding
    gt = supervise(masked)
    cols = gt["spv_j_ids"] % 8
    assert len(cols) > 0 and cols.max() < 4


def test_no_overlap_gives_empty_ground_truth():
    far = synthetic_triplet(0)
    far["center0"] = far["center0"] + torch.tensor([500.0, 0.0, 0.0])  # the query looks 500 m away
    gt = supervise(default_collate([far]))
    assert len(gt["spv_b_ids"]) == 0 and gt["conf_gt"].sum() == 0


def test_missing_geometry_is_named():
    batch = default_collate([synthetic_triplet(0)])
    del batch["truth_depth1"]
    with pytest.raises(KeyError, match="truth_depth1"):
        supervise(batch)


def test_losses_run_on_the_supervision(batch):
    """The dict feeds the model's training pairs and both losses; fine targets lie within the window."""
    torch.manual_seed(0)
    model = GeoLoFTR(get_config("tiny")).train()
    gt = supervise(batch)
    out = model({**batch, **gt})
    losses = loftr_loss(out, gt)
    assert torch.isfinite(losses["loss"]) and losses["n_fine"] > 0
    target, inside = fine_targets(out, gt)
    assert inside.any() and target[inside].abs().max() < 1.0
    losses["loss"].backward()
    assert model.backbone_depth.layer1[0].conv1.weight.grad is not None
