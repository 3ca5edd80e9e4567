import math

import pytest
import torch

from geoloftr.config import get_config
from geoloftr.losses import coarse_loss, coarse_supervision, fine_loss, fine_targets, loftr_loss
from geoloftr.model import GeoLoFTR, LoFTR, coarse_cell_pixels
from geoloftr.preprocess import normalize_depth

HW_C = (4, 6)  # a 32 x 48 px image


def shift(dx: float, dy: float = 0.0):
    return lambda pts: pts + torch.tensor([dx, dy])


@pytest.fixture
def cells():
    return coarse_cell_pixels(HW_C)[None]  # [1, 24, 2]


def test_identity_warp_matches_every_cell(cells):
    gt = coarse_supervision(cells, cells, HW_C, HW_C)
    assert torch.equal(gt["conf_gt"][0], torch.eye(24))
    assert torch.equal(gt["spv_i_ids"], gt["spv_j_ids"]) and len(gt["spv_b_ids"]) == 24


def test_shift_by_one_cell(cells):
    gt = coarse_supervision(shift(8)(cells), shift(-8)(cells), HW_C, HW_C)
    # the last column warps off the window and has no match
    assert len(gt["spv_i_ids"]) == 4 * 5
    assert torch.equal(gt["spv_j_ids"], gt["spv_i_ids"] + 1)
    assert (gt["spv_i_ids"] % 6 != 5).all()


def test_round_trip_drops_many_to_one(cells):
    # a 2x zoom-out: two query cells land in one window cell, which warps back to only one of them
    w01 = cells / 2
    w10 = cells * 2
    gt = coarse_supervision(w01, w10, HW_C, HW_C)
    assert (gt["conf_gt"].sum(1) <= 1).all()
    assert all((w10[0, j] == cells[0, i]).all() for i, j in zip(gt["spv_i_ids"], gt["spv_j_ids"], strict=True))
    without = coarse_supervision(w01, None, HW_C, HW_C)
    assert len(without["spv_i_ids"]) > len(gt["spv_i_ids"])


def test_invalid_warps_and_masks(cells):
    w01 = cells.clone()
    w01[0, 0] = float("nan")
    mask1 = torch.ones(1, 32, 48, dtype=torch.bool)
    mask1[:, :, 40:] = False  # last column of cells is padding
    gt = coarse_supervision(w01, cells, HW_C, HW_C, mask1=mask1)
    assert 0 not in gt["spv_i_ids"].tolist()
    assert (gt["spv_j_ids"] % 6 != 5).all()
    assert torch.isnan(gt["spv_w_pt0_i"][0, 0]).all()


def test_focal_loss_values():
    conf_gt = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    conf = torch.tensor([[[0.5, 0.2], [0.1, 0.0]]])
    out = {"conf_matrix": conf}
    pos = -0.25 * 0.5**2 * math.log(0.5)
    negs = [-0.25 * p**2 * math.log(1 - p) for p in (0.2, 0.1, 1e-6)]
    expected = pos + sum(negs) / 3
    assert coarse_loss(out, {"conf_gt": conf_gt}).item() == pytest.approx(expected, rel=1e-5)
    weighted = coarse_loss(out, {"conf_gt": conf_gt}, pos_weight=2.0, neg_weight=0.5).item()
    assert weighted == pytest.approx(2 * pos + 0.5 * sum(negs) / 3, rel=1e-5)
    # a confident correct prediction costs (almost) nothing, a confident wrong one a lot
    good = coarse_loss({"conf_matrix": conf_gt * 0.999}, {"conf_gt": conf_gt})
    bad = coarse_loss({"conf_matrix": 1 - conf_gt}, {"conf_gt": conf_gt})
    assert good < 1e-6 < 1.0 < bad


def test_focal_loss_ignores_padding():
    conf_gt = torch.zeros(1, 2, 2)
    conf = torch.tensor([[[0.0, 0.9], [0.0, 0.0]]], requires_grad=True)
    mask0 = torch.tensor([[[True, True]]])  # hw (1, 2)
    mask1 = torch.tensor([[[True, False]]])
    out = {"conf_matrix": conf, "mask0_c": mask0, "mask1_c": mask1}
    assert coarse_loss(out, {"conf_gt": conf_gt}).item() < 1e-10  # the 0.9 sits in a padded column
    coarse_loss(out, {"conf_gt": conf_gt}).backward()  # no positives: still differentiable


def _fine_out(expec_f, j_ids):
    m = len(j_ids)
    return {
        "expec_f": expec_f,
        "fine_b_ids": torch.zeros(m, dtype=torch.long),
        "fine_i_ids": torch.arange(m),
        "fine_j_ids": torch.tensor(j_ids),
        "hw1_c": HW_C,
        "fine_radius_px": 4,
    }


def test_fine_loss_inside_window_weighted_by_inverse_std():
    # query cells 0..2 warp to (10, 1), (20, 20) and NaN; refined against window cells 1, 0, 0
    w = torch.full((1, 24, 2), float("nan"))
    w[0, 0] = torch.tensor([10.0, 1.0])  # cell 1 sits at (8, 0): offset (0.5, 0.25), inside
    w[0, 1] = torch.tensor([20.0, 20.0])  # cell 0 at (0, 0): offset (5, 5), outside
    gt = {"spv_w_pt0_i": w}
    expec_f = torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 0.1], [0.3, 0.0, 0.2]])
    out = _fine_out(expec_f, [1, 0, 0])
    target, inside = fine_targets(out, gt)
    assert torch.allclose(target[0], torch.tensor([0.5, 0.25]))
    assert inside.tolist() == [True, False, False]
    assert fine_loss(out, gt).item() == pytest.approx(0.5**2 + 0.25**2)
    # two inside: weights 1/std normalised to mean 1
    w[0, 1] = torch.tensor([1.0, 0.0])
    expec_f2 = torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 0.25], [0.0, 0.0, 1.0]], requires_grad=True)
    out2 = _fine_out(expec_f2, [1, 0, 0])
    w_inv = torch.tensor([2.0, 4.0])
    w_inv = w_inv / w_inv.mean()
    expected = (w_inv[0] * (0.5**2 + 0.25**2) + w_inv[1] * 0.25**2) / 2
    loss = fine_loss(out2, {"spv_w_pt0_i": w})
    assert loss.item() == pytest.approx(expected.item())
    loss.backward()
    assert expec_f2.grad[:, 2].abs().sum() == 0  # the std weight is detached


def test_fine_loss_with_nothing_inside_is_zero_and_differentiable():
    expec_f = torch.zeros(2, 3, requires_grad=True)
    out = _fine_out(expec_f, [0, 0])
    loss = fine_loss(out, {"spv_w_pt0_i": torch.full((1, 24, 2), 100.0)})
    assert loss.item() == 0.0
    loss.backward()


@pytest.mark.parametrize("cls", [LoFTR, GeoLoFTR])
def test_training_learns_a_shift(cls):
    """Supervision -> forward -> loss -> AdamW on one pair whose window is the query shifted by one cell."""
    torch.manual_seed(0)
    model = cls(get_config("tiny")).train()
    g = torch.Generator().manual_seed(3)
    image = torch.rand(2, 1, 64, 72, generator=g)
    query, window = image[..., :64], image[..., 8:]  # window pixel x = query pixel x - 8
    depth = torch.from_numpy(normalize_depth((torch.rand(2, 1, 64, 64, generator=g) + 1).numpy()))
    hw = (8, 8)
    cells = coarse_cell_pixels(hw).expand(2, -1, -1)
    gt = coarse_supervision(cells - torch.tensor([8.0, 0.0]), cells + torch.tensor([8.0, 0.0]), hw, hw)
    batch = {"image0": query, "image1": window, "depth1": depth, **gt}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(20):
        loss = loftr_loss(model(batch), gt)
        opt.zero_grad()
        loss["loss"].backward()
        opt.step()
        losses.append(loss["loss_c"].item())
    assert loss["n_fine"] > 0
    assert all(p.grad is not None for p in model.parameters())
    assert losses[-1] < 0.25 * losses[0]
    with torch.no_grad():
        out = model.eval()(batch)
    assert len(out["mkpts0"]) >= 10
    # nearly every match found the true cell, one to the left in the window (random guessing: ~2%)
    right = ((out["mkpts1"] - out["mkpts0"] + torch.tensor([8.0, 0.0])).abs() <= 4 + 1e-4).all(1)
    assert right.float().mean() >= 0.8, right.float().mean()
