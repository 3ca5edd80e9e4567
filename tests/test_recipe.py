"""geoloftr.recipe and geoloftr.augment on their own, without triplets: the learning-rate schedule, the
parameter groups of --geo-lr-scale, --gate-lr and --backbone-lr-scale, map image dropout (gated and
ungated) and the seeded augmentation."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from geoloftr.augment import augment, seed_for
from geoloftr.config import get_config
from geoloftr.model import build_model
from geoloftr.recipe import TrainConfig, drop_map_images, lr_factor, param_groups
from martian_cli.errors import UserError


def test_lr_schedule():
    cfg = TrainConfig(triplets="t", out="o", steps=1000, warmup=100)
    assert lr_factor(0, cfg) == pytest.approx(0.01) and lr_factor(99, cfg) == pytest.approx(1.0)
    assert lr_factor(550, cfg) == pytest.approx(0.5) and lr_factor(999, cfg) < 1e-4
    step = TrainConfig(triplets="t", out="o", steps=3000, warmup=100, decay="step")
    assert [lr_factor(s, step) for s in (500, 900, 1300, 2999)] == [1.0, 0.5, 0.25, 1 / 32]


def test_geo_lr_scale_speeds_up_the_depth_branch_and_mergers_only():
    residual = dataclasses.replace(get_config("tiny"), merger_residual=True)
    geo = build_model("geoloftr", residual, pretrained=False)
    cfg = TrainConfig(triplets="t", out="o", lr=1e-3, geo_lr_scale=10)
    groups = param_groups(geo, cfg)
    names = {id(p): n for n, p in geo.named_parameters()}
    rest, scaled, *gates = ([names[id(p)] for p in g["params"]] for g in groups)
    assert all(not n.startswith(("backbone_depth.", "geo_merger_")) for n in rest)
    assert any(n.startswith("backbone_depth.") for n in scaled) and groups[1]["lr"] == pytest.approx(1e-2)
    # the gates of the residual mergers would decay back towards closed under weight decay: they have none
    assert sorted(gates[0]) == ["geo_merger_coarse.gate", "geo_merger_fine.gate"] and groups[2]["weight_decay"] == 0.0
    assert sum(len(g["params"]) for g in groups) == len(list(geo.parameters()))
    # the default keeps one group, so runs checkpointed before the option resume as they were
    assert len(param_groups(geo, TrainConfig(triplets="t", out="o"))) == 1
    loftr = build_model("loftr", get_config("tiny"), pretrained=False)
    assert len(param_groups(loftr, cfg)) == 1
    # the gates alone at their own rate: the rest of Geo-LoFTR keeps --lr
    gated = param_groups(geo, TrainConfig(triplets="t", out="o", lr=1e-3, gate_lr=0.05))
    assert [g.get("lr") for g in gated] == [None, pytest.approx(1e-3), 0.05] and gated[2]["weight_decay"] == 0.0


def test_backbone_lr_scale_slows_the_pretrained_blocks_only():
    geo = build_model("geoloftr", get_config("aliked-tuned"), pretrained=False)
    cfg = TrainConfig(triplets="t", out="o", lr=1e-3, geo_lr_scale=10, backbone_lr_scale=0.3)
    groups = param_groups(geo, cfg)
    names = {id(p): n for n, p in geo.named_parameters()}
    blocks = [names[id(p)] for p in groups[-1]["params"]]
    assert groups[-1]["lr"] == pytest.approx(3e-4)
    assert blocks and all(n.startswith(("backbone.block1.", "backbone.block2.", "backbone.block3.")) for n in blocks)
    assert [g.get("lr") for g in groups[:2]] == [None, pytest.approx(1e-2)]  # the rest as without the option
    assert sum(len(g["params"]) for g in groups) == len(list(geo.parameters()))
    assert len(param_groups(geo, TrainConfig(triplets="t", out="o"))) == 1
    with pytest.raises(UserError, match="--backbone-lr-scale"):
        TrainConfig(triplets="t", out="o", config="aliked-tuned", backbone_lr_scale=0).check()


def test_map_image_dropout_blanks_whole_map_images_and_keeps_their_depth():
    torch.manual_seed(0)
    batch = {"image0": torch.rand(64, 1, 8, 8), "image1": torch.rand(64, 1, 8, 8) + 0.1,
             "depth1": torch.rand(64, 1, 8, 8)}
    torch.manual_seed(1)
    out = drop_map_images(batch, 0.5)
    blank = out["image1"].flatten(1).amax(1) == 0
    assert 16 < int(blank.sum()) < 48  # about half, each image wholly blank or untouched
    assert torch.equal(out["image1"][~blank], batch["image1"][~blank])
    assert out["depth1"] is batch["depth1"] and out["image0"] is batch["image0"]
    assert drop_map_images(batch, 0.0) is batch
    assert "depth_only1" not in out
    torch.manual_seed(1)
    flagged = drop_map_images(batch, 0.5, ungated=True)  # the same draws: the same windows, now flagged
    assert torch.equal(flagged["depth_only1"], blank) and torch.equal(flagged["image1"], out["image1"])


def test_ungated_dropout_gives_the_depth_branch_a_gradient_through_closed_gates():
    """With gates at 0 a depth-only window's loss reaches no depth-branch weight; ungated, it does, and the
    flagged windows' map features are the mergers' output alone."""
    from geoloftr.model import build_model

    torch.manual_seed(0)
    model = build_model("geoloftr", dataclasses.replace(get_config("tiny"), merger_residual=True)).train()
    img, dep = torch.rand(2, 1, 64, 64), torch.rand(2, 1, 64, 64)
    flags = torch.tensor([True, False])
    for depth_only, reaches in ((None, False), (flags, True)):
        model.zero_grad()
        f = model.encode_map(img, dep, depth_only=depth_only)
        (f["coarse"][0].square().mean() + f["fine"][0].square().mean()).backward()
        grad = sum(float(p.grad.abs().sum()) for p in model.backbone_depth.parameters() if p.grad is not None)
        assert (grad > 0) == reaches, (depth_only, grad)
    with torch.no_grad():
        gated, ungated = model.encode_map(img, dep), model.encode_map(img, dep, depth_only=flags)
    assert torch.equal(gated["coarse"][1], ungated["coarse"][1])  # the unflagged window keeps its gated features
    assert not torch.allclose(gated["coarse"][0], ungated["coarse"][0])


def test_augment_is_deterministic_and_bounded():
    img = torch.rand(1, 32, 32, generator=torch.Generator().manual_seed(0))
    a, b = augment(img, seed_for(0, 1, 2)), augment(img, seed_for(0, 1, 2))
    c = augment(img, seed_for(0, 1, 3))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == img.shape and a.min() >= 0 and a.max() <= 1
    assert torch.corrcoef(torch.stack([a.flatten(), img.flatten()]))[0, 1] > 0.8  # same picture, new exposure
