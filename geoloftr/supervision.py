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

import numpy as np
import torch
from torch import Tensor

from .losses import coarse_supervision
from .model import STRIDE_C, coarse_cell_pixels
from .warp import GEOMETRY_KEYS, warp_query_to_window, warp_window_to_query


def _warped(warp, batch: dict, pts: Tensor) -> Tensor:
    """Cell pixels [L, 2] warped for every pair of the batch -> [B, L, 2], NaN where invalid."""
    uv, valid = warp(batch, pts)
    return torch.where(valid[..., None], uv, torch.full_like(uv, float("nan")))


def coarse_ground_truth(geometry: dict, hw0_c: tuple[int, int], hw1_c: tuple[int, int],
                        mask0: Tensor | None = None, mask1: Tensor | None = None) -> dict[str, Tensor]:
    """LoFTR's mutual coarse ground truth (`losses.coarse_supervision`) of batched warp geometry."""
    device = torch.as_tensor(geometry["depth0"]).device
    w_pt0_i = _warped(warp_query_to_window, geometry, coarse_cell_pixels(hw0_c, device=device))
    w_pt1_j = _warped(warp_window_to_query, geometry, coarse_cell_pixels(hw1_c, device=device))
    return coarse_supervision(w_pt0_i, w_pt1_j, hw0_c, hw1_c, mask0, mask1)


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
    return coarse_ground_truth(batch, hw0_c, hw1_c, batch.get("mask0"), batch.get("mask1"))


def coarse_matches(sample: dict):
    """The coarse ground-truth pairs of one triplet, (i_ids, j_ids), or of a batch, (b_ids, i_ids, j_ids):
    row-major indices into the query and window 1/8 grids (numpy or torch geometry)."""
    batched = np.ndim(sample["depth0"]) == 3
    geometry = {k: torch.as_tensor(np.asarray(sample[k]) if not torch.is_tensor(sample[k]) else sample[k])
                for k in GEOMETRY_KEYS}
    if not batched:
        geometry = {k: v.unsqueeze(0) for k, v in geometry.items()}
    h0, w0 = geometry["depth0"].shape[-2:]
    h1, w1 = geometry["truth_depth1"].shape[-2:]
    gt = coarse_ground_truth(geometry, (h0 // STRIDE_C, w0 // STRIDE_C), (h1 // STRIDE_C, w1 // STRIDE_C))
    ids = (gt["spv_b_ids"], gt["spv_i_ids"], gt["spv_j_ids"])
    return ids if batched else ids[1:]
