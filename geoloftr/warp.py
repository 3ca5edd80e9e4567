"""Ground-truth geometry of a triplet: which query pixel lands on which map-window pixel.

The query (image 0) is a perspective camera, the map window (image 1) an orthographic nadir view.
Both warps use the TRUE geometry: the query's rendered depth with its true pose, and the window's
true-surface depth (`truth_depth1`), never the product DTM the model sees as `depth1`.

Frames. Each triplet has its own local frame L: world W translated so that the origin is the
window's top-left pixel corner at height `z_top` (x east, y north, z up, metres). Local coordinates
keep float32 exact to ~1e-4 m where world northings of a Mars site reach 1e6 m. Window pixel (u, v)
(pixel centres at integers, as everywhere here) is the ground point x = (u + 0.5) res_x,
y = -(v + 0.5) res_y, z = -truth_depth1[v, u].

Sample keys (a triplet as stored, or a batch of them with a leading batch dimension):
    depth0        (H0, W0)  query depth along the optical axis, metres, NaN where none
    K0            (3, 3)    query intrinsics at the stored size
    R_world_from_cam0 (3, 3) query attitude (OpenCV camera axes)
    center0       (3,)      query camera centre in L, metres
    truth_depth1  (H1, W1)  window depth of the true surface below z_top, metres, NaN where none
    res1          (2,)      metres per window pixel along x and y

Stored vs computed: the triplet stores this geometry and the correspondences are computed on load
(here, on whatever device the batch lives on). The warp is a few vectorised operations on ~5 K points,
it serves any coarse scale and the sub-pixel fine targets from one exact definition, and stored match
lists would tie the data to one model's grid while taking as much space as the depth they come from.

Visibility. A warped point is kept only where both geometries agree: the true-surface point reached
through the window and the point seen by the query must have the same query depth within
`OCCLUSION_REL_TOL` (relative). 1% is 0.6 m at 64 m and 2 m at 200 m: far above interpolation error
on sub-metre relief, far below the metres that separate an occluded point from its occluder.
(LoFTR's 0.2 was set for MegaDepth's scenes, where depths vary by orders of magnitude.)
"""

from __future__ import annotations

import numpy as np
import torch

OCCLUSION_REL_TOL = 0.01

GEOMETRY_KEYS = ("depth0", "K0", "R_world_from_cam0", "center0", "truth_depth1", "res1")


IMAGE_KEYS = ("depth0", "truth_depth1")


def _batched(sample: dict) -> tuple[dict, bool]:
    """Geometry of `sample` as tensors with a batch dimension, and whether it had one. Poses and
    points are float64 (sub-millimetre over a site); depth maps stay float32, sampled into float64."""
    out = {}
    for k in GEOMETRY_KEYS:
        v = sample[k] if torch.is_tensor(sample[k]) else torch.as_tensor(np.asarray(sample[k]))
        out[k] = v.to(torch.float32 if k in IMAGE_KEYS else torch.float64)
    batched = out["depth0"].dim() == 3
    if not batched:
        out = {k: v.unsqueeze(0) for k, v in out.items()}
    return out, batched


def _points(uv, batched: bool, like: torch.Tensor) -> torch.Tensor:
    uv = (uv if torch.is_tensor(uv) else torch.as_tensor(np.asarray(uv))).to(like.device, torch.float64)
    if uv.dim() == 2 and batched:
        uv = uv.unsqueeze(0).expand(like.shape[0], -1, -1)
    return uv if batched else uv.unsqueeze(0)


def sample_pixels_batch(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of (B, H, W) at pixel coordinates (B, N, 2); NaN outside or next to NaN (the batched
    torch counterpart of `martian_cli.site.sample_pixels`)."""
    b, h, w = img.shape
    uv = torch.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)  # undefined points fall outside
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    # clamping the cell (not the point) keeps the last row/column exact with weight 1 on it
    c0 = torch.floor(u).clamp(0, max(w - 2, 0))
    r0 = torch.floor(v).clamp(0, max(h - 2, 0))
    fc, fr = (u - c0).clamp(0, 1), (v - r0).clamp(0, 1)
    c0, r0 = c0.long(), r0.long()
    c1, r1 = (c0 + 1).clamp(max=w - 1), (r0 + 1).clamp(max=h - 1)
    flat = img.reshape(b, -1)

    def at(r, c):
        return torch.gather(flat, 1, r * w + c)

    val = (at(r0, c0) * (1 - fc) * (1 - fr) + at(r0, c1) * fc * (1 - fr)
           + at(r1, c0) * (1 - fc) * fr + at(r1, c1) * fc * fr)  # float64 weights: float64 samples
    return torch.where(inside, val, torch.full_like(val, float("nan")))


def _cam_depth(g: dict, pts_local: torch.Tensor) -> torch.Tensor:
    """Query-camera coordinates (B, N, 3) of local points (B, N, 3)."""
    return torch.einsum("bnk,bkj->bnj", pts_local - g["center0"][:, None, :], g["R_world_from_cam0"])


def _window_point(g: dict, uv1: torch.Tensor, d1: torch.Tensor) -> torch.Tensor:
    res = g["res1"][:, None, :]
    return torch.stack([(uv1[..., 0] + 0.5) * res[..., 0], -(uv1[..., 1] + 0.5) * res[..., 1], -d1], dim=-1)


def _agree(d_a: torch.Tensor, d_b: torch.Tensor, rel_tol: float) -> torch.Tensor:
    ok = torch.isfinite(d_a) & torch.isfinite(d_b) & (d_b > 0)
    return ok & ((d_a - d_b).abs() <= rel_tol * d_b.abs())


def _inside(uv: torch.Tensor, h: int, w: int) -> torch.Tensor:
    return (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)


def _out(uv: torch.Tensor, valid: torch.Tensor, batched: bool):
    uv = uv.to(torch.float32)
    return (uv, valid) if batched else (uv[0], valid[0])


def warp_query_to_window(sample: dict, uv0, rel_tol: float = OCCLUSION_REL_TOL):
    """Query pixels (N, 2) or (B, N, 2) -> window pixels of the same shape, and a validity mask.

    Valid where the query sees the point (finite depth), it lands inside the window, and the
    window's true surface there gives the same query depth within `rel_tol`.
    """
    g, batched = _batched(sample)
    uv0 = _points(uv0, batched, g["depth0"])
    d0 = sample_pixels_batch(g["depth0"], uv0)
    K = g["K0"]
    x = (uv0[..., 0] - K[:, None, 0, 2]) / K[:, None, 0, 0] * d0
    y = (uv0[..., 1] - K[:, None, 1, 2]) / K[:, None, 1, 1] * d0
    cam = torch.stack([x, y, d0], dim=-1)
    pts = torch.einsum("bij,bnj->bni", g["R_world_from_cam0"], cam) + g["center0"][:, None, :]
    res = g["res1"][:, None, :]
    uv1 = torch.stack([pts[..., 0] / res[..., 0] - 0.5, -pts[..., 1] / res[..., 1] - 0.5], dim=-1)
    h1, w1 = g["truth_depth1"].shape[-2:]
    d1 = sample_pixels_batch(g["truth_depth1"], uv1)
    d_via_window = _cam_depth(g, _window_point(g, uv1, d1))[..., 2]
    valid = _inside(uv1, h1, w1) & _agree(d_via_window, d0, rel_tol)
    return _out(uv1, valid, batched)


def warp_window_to_query(sample: dict, uv1, rel_tol: float = OCCLUSION_REL_TOL):
    """Window pixels (N, 2) or (B, N, 2) -> query pixels, and a validity mask.

    Valid where the window has true depth, the point lies in front of the query camera and inside
    its image, and is not occluded: its depth equals the query's rendered depth within `rel_tol`.
    """
    g, batched = _batched(sample)
    uv1 = _points(uv1, batched, g["depth0"])
    d1 = sample_pixels_batch(g["truth_depth1"], uv1)
    cam = _cam_depth(g, _window_point(g, uv1, d1))
    K = g["K0"]
    z = cam[..., 2]
    u = K[:, None, 0, 0] * cam[..., 0] / z + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * cam[..., 1] / z + K[:, None, 1, 2]
    uv0 = torch.stack([u, v], dim=-1)
    h0, w0 = g["depth0"].shape[-2:]
    d_seen = sample_pixels_batch(g["depth0"], uv0)
    valid = (z > 0) & _inside(uv0, h0, w0) & _agree(z, d_seen, rel_tol)
    return _out(uv0, valid, batched)
