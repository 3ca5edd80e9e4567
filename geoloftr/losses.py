"""Ground truth from warps, and the LoFTR losses (coarse focal loss, fine L2 weighted by inverse std).

Ground truth dict (what `coarse_supervision` returns and `loftr_loss` reads), for a batch of B pairs
with L0 query and L1 map-window coarse cells (row-major, cell (col, row) on pixel (8 col, 8 row)):

    conf_gt      [B, L0, L1] float 0/1   1 where query cell i and window cell j correspond
    spv_b_ids    [K] long                the nonzeros of conf_gt: pair index,
    spv_i_ids    [K] long                query cell,
    spv_j_ids    [K] long                window cell (the model pads its fine stage with these in training)
    spv_w_pt0_i  [B, L0, 2] float        every query cell's pixel warped into the map window (x, y),
                                         NaN where the warp is invalid; the fine target of any refined pair

Building it from a ground-truth warp (query pixels -> window pixels and back, NaN where invalid):

    pts0 = coarse_cell_pixels(hw0_c)                       # [L0, 2], geoloftr.model
    pts1 = coarse_cell_pixels(hw1_c)                       # [L1, 2]
    gt = coarse_supervision(warp_0to1(pts0), warp_1to0(pts1), hw0_c, hw1_c, mask0, mask1)

A cell i of the query matches the window cell j nearest to its warp when that lands in the valid
window grid and j's own warp lands back in cell i (the mutual check of LoFTR). Pass `w_pt1_j=None`
to skip the round trip when no inverse warp exists.

Losses (LoFTR, dual-softmax variant): focal loss on the confidence matrix, alpha 0.25, gamma 2, the
positive and negative terms averaged separately and weighted; fine loss: squared L2 between predicted
and true offsets in units of the fine window radius (4 px), for refined pairs whose true offset lies
inside the window (|offset| < 1 on both axes), each weighted by its inverse predicted std, detached
and normalised to mean 1 over those pairs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .model import STRIDE_C


def _nearest_cell(pts: Tensor, hw_c: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Pixels [..., 2] -> (row-major id of the nearest coarse cell, inside the grid and finite)."""
    cell = torch.round(torch.nan_to_num(pts, nan=-1e6) / STRIDE_C)
    col, row = cell[..., 0], cell[..., 1]
    inside = torch.isfinite(pts).all(-1) & (col >= 0) & (col < hw_c[1]) & (row >= 0) & (row < hw_c[0])
    ids = torch.where(inside, row * hw_c[1] + col, torch.zeros_like(col)).long()
    return ids, inside


def coarse_supervision(
    w_pt0_i: Tensor,
    w_pt1_j: Tensor | None,
    hw0_c: tuple[int, int],
    hw1_c: tuple[int, int],
    mask0: Tensor | None = None,
    mask1: Tensor | None = None,
) -> dict[str, Tensor]:
    """Ground truth dict (module docstring) from warped coarse cell positions.

    w_pt0_i: [B, L0, 2] query cells warped into window pixels; w_pt1_j: [B, L1, 2] window cells warped
    into query pixels, or None; NaN marks invalid warps (no depth, off the image, occluded).
    mask0, mask1: optional [B, H, W] bool image masks (True = valid); padded cells never match.
    """
    b, l0 = w_pt0_i.shape[:2]
    l1 = hw1_c[0] * hw1_c[1]
    j, ok = _nearest_cell(w_pt0_i, hw1_c)
    if mask1 is not None:
        ok &= torch.gather(mask1[:, ::STRIDE_C, ::STRIDE_C].reshape(b, l1).bool(), 1, j)
    if mask0 is not None:
        ok &= mask0[:, ::STRIDE_C, ::STRIDE_C].reshape(b, l0).bool()
    if w_pt1_j is not None:
        back, back_ok = _nearest_cell(w_pt1_j, hw0_c)
        here = torch.arange(l0, device=j.device).expand(b, l0)
        ok &= torch.gather(back_ok, 1, j) & (torch.gather(back, 1, j) == here)
    b_ids, i_ids = torch.where(ok)
    j_ids = j[b_ids, i_ids]
    conf_gt = torch.zeros(b, l0, l1, device=w_pt0_i.device)
    conf_gt[b_ids, i_ids, j_ids] = 1.0
    w = torch.where(torch.isfinite(w_pt0_i).all(-1, keepdim=True), w_pt0_i, torch.full_like(w_pt0_i, float("nan")))
    return {"conf_gt": conf_gt, "spv_b_ids": b_ids, "spv_i_ids": i_ids, "spv_j_ids": j_ids, "spv_w_pt0_i": w}


def coarse_loss(
    out: dict,
    gt: dict,
    alpha: float = 0.25,
    gamma: float = 2.0,
    pos_weight: float = 1.0,
    neg_weight: float = 1.0,
) -> Tensor:
    """Focal loss on out['conf_matrix'] against gt['conf_gt']; padded cells (out['mask*_c']) are ignored."""
    conf = out["conf_matrix"].float().clamp(1e-6, 1 - 1e-6)
    target = gt["conf_gt"].to(conf.device)
    pos = target == 1
    neg = ~pos
    if out.get("mask0_c") is not None:
        valid = out["mask0_c"].flatten(1)[:, :, None] & out["mask1_c"].flatten(1)[:, None, :]
        pos, neg = pos & valid, neg & valid
    # an empty term contributes 0 but stays in the graph, so backward and DDP see every parameter
    zero = conf.sum() * 0.0
    loss_pos = (-alpha * (1 - conf[pos]) ** gamma * conf[pos].log()).mean() if pos.any() else zero
    loss_neg = (-alpha * conf[neg] ** gamma * (1 - conf[neg]).log()).mean() if neg.any() else zero
    return pos_weight * loss_pos + neg_weight * loss_neg


def fine_targets(out: dict, gt: dict, correct_thr: float = 1.0) -> tuple[Tensor, Tensor]:
    """True offsets [M, 2] of the refined pairs in window-radius units, and which lie inside the window."""
    b, i, j = out["fine_b_ids"], out["fine_i_ids"], out["fine_j_ids"]
    w1 = out["hw1_c"][1]
    cell1 = torch.stack([j % w1, j // w1], dim=1).to(out["expec_f"].dtype) * STRIDE_C
    target = (gt["spv_w_pt0_i"].to(cell1.device)[b, i] - cell1) / out["fine_radius_px"]
    inside = torch.isfinite(target).all(-1) & (target.abs().amax(-1) < correct_thr)
    return target, inside


def fine_loss(out: dict, gt: dict, correct_thr: float = 1.0) -> Tensor:
    """L2 with inverse-std weights over the refined pairs whose true offset lies inside the window."""
    expec_f = out["expec_f"]
    target, inside = fine_targets(out, gt, correct_thr)
    if not inside.any():
        return expec_f.sum() * 0.0
    pred, std = expec_f[inside, :2], expec_f[inside, 2]
    inv_std = 1.0 / std.clamp_min(1e-10)
    weight = (inv_std / inv_std.mean()).detach()
    return (((pred - target[inside]) ** 2).sum(-1) * weight).mean()


def loftr_loss(
    out: dict,
    gt: dict,
    coarse_weight: float = 1.0,
    fine_weight: float = 1.0,
    **coarse_kwargs,
) -> dict[str, Tensor]:
    """{'loss': weighted sum, 'loss_c', 'loss_f' (detached), 'n_fine': pairs the fine loss used}."""
    loss_c = coarse_loss(out, gt, **coarse_kwargs)
    loss_f = fine_loss(out, gt)
    n_fine = fine_targets(out, gt)[1].sum()
    return {
        "loss": coarse_weight * loss_c + fine_weight * loss_f,
        "loss_c": loss_c.detach(),
        "loss_f": loss_f.detach(),
        "n_fine": n_fine,
    }
