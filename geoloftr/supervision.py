"""Ground truth for one training batch: triplet geometry -> the dict `geoloftr.losses` reads.

The coarse cells of both images (1/8 grid, cell (col, row) on pixel (8 col, 8 row)) are warped through
the true geometry (`geoloftr.warp`) both ways; `losses.coarse_supervision` keeps the mutual pairs.
The warped query cells (`spv_w_pt0_i`, full-resolution pixels) are also the fine targets: the fine
stage refines a pair on the 1/2 features inside a 5x5 window (radius 4 px) centred on the window cell,
and the loss compares its offset with `spv_w_pt0_i - cell`. Which pairs go to the fine stage in a
training step (a share `train_coarse_percent` of the candidates, padded with ground-truth pairs) is
chosen by the model's coarse matching (`ModelConfig.train_coarse_percent`, 0.3 as Geo-LoFTR's config).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .losses import coarse_supervision
from .model import STRIDE_C, coarse_cell_pixels
from .warp import GEOMETRY_KEYS, warp_query_to_window, warp_window_to_query


def _warped(warp, batch: dict, pts: Tensor) -> Tensor:
    """Cell pixels [L, 2] warped for every pair of the batch -> [B, L, 2], NaN where invalid."""
    uv, valid = warp(batch, pts)
    return torch.where(valid[..., None], uv, torch.full_like(uv, float("nan")))


def supervise(batch: dict) -> dict[str, Tensor]:
    """Ground truth (conf_gt, spv_b_ids/i_ids/j_ids, spv_w_pt0_i) for a collated batch of triplets.

    `batch` holds image0 [B, 1, H0, W0], image1 [B, 1, H1, W1], the warp geometry
    (`geoloftr.warp.GEOMETRY_KEYS`, with a batch dimension) and optionally mask0/mask1 [B, H, W].
    Everything is computed on the device of the batch's geometry.
    """
    missing = [k for k in GEOMETRY_KEYS if k not in batch]
    if missing:
        raise KeyError(f"batch lacks the ground-truth geometry {missing} (see geoloftr.warp)")
    h0, w0 = batch["image0"].shape[-2:]
    h1, w1 = batch["image1"].shape[-2:]
    hw0_c, hw1_c = (h0 // STRIDE_C, w0 // STRIDE_C), (h1 // STRIDE_C, w1 // STRIDE_C)
    device = batch["depth0"].device
    w_pt0_i = _warped(warp_query_to_window, batch, coarse_cell_pixels(hw0_c, device=device))
    w_pt1_j = _warped(warp_window_to_query, batch, coarse_cell_pixels(hw1_c, device=device))
    return coarse_supervision(w_pt0_i, w_pt1_j, hw0_c, hw1_c, batch.get("mask0"), batch.get("mask1"))
