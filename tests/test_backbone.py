"""Image backbones: the pretrained ALIKED blocks, on LoFTR's cell convention, frozen or trained."""

from __future__ import annotations

import math

import pytest
import torch

from geoloftr.backbone import (
    ALIKED_COARSE_OFFSET_PX,
    ALIKED_FINE_OFFSET_PX,
    SUNLIT_TYPICAL_SLOPE,
    AlikedBackbone,
    ReliefBackbone,
    _shift_back,
    shaded_relief,
    sunlit_relief,
)
from geoloftr.checkpoints import load_model, save_checkpoint
from geoloftr.config import get_config
from geoloftr.model import build_model
from martian_cli.errors import UserError


@pytest.mark.parametrize("stride,offset_px", [(2, ALIKED_FINE_OFFSET_PX), (8, ALIKED_COARSE_OFFSET_PX)])
def test_shift_back_puts_cell_k_on_pixel_stride_k(stride, offset_px):
    """A feature that is a linear function of its cell's pixel position, as average pooling makes it
    (cell k at stride k + offset), reads stride k after the shift (away from the first row/column)."""
    k = torch.arange(12, dtype=torch.float32)
    feat = (3.0 * (stride * k + offset_px)[None, :] + 0.5 * (stride * k + offset_px)[:, None])[None, None]
    got = _shift_back(feat, offset_px / stride)[0, 0, 1:, 1:]
    want = 3.0 * (stride * k)[None, 1:] + 0.5 * (stride * k)[1:, None]
    torch.testing.assert_close(got, want)


def test_pretrained_blocks_are_frozen_and_keep_their_statistics():
    bb = AlikedBackbone(get_config("aliked")).train()
    assert not any(p.requires_grad for b in (bb.block1, bb.block2, bb.block3) for p in b.parameters())
    assert all(p.requires_grad for p in bb.head_coarse.parameters())
    assert not bb.block2.training and bb.head_coarse.training
    coarse, fine = bb(torch.rand(2, 1, 48, 64))
    assert coarse.shape == (2, 128, 6, 8) and fine.shape == (2, 64, 24, 32)
    trained = AlikedBackbone(get_config("aliked-tuned")).train()
    assert all(p.requires_grad for p in trained.block3.parameters())
    # trained on batches of 4 windows, the blocks still normalise with their pretrained statistics
    assert not trained.block2.training
    before = trained.block2.bn1.running_mean.clone()
    coarse, _ = trained(torch.rand(2, 1, 48, 64))
    coarse.sum().backward()
    assert trained.block2.conv1.weight.grad is not None
    torch.testing.assert_close(trained.block2.bn1.running_mean, before)


def test_aliked_models_round_trip_through_checkpoints(tmp_path):
    model = build_model("geoloftr", get_config("aliked")).eval()
    save_checkpoint(tmp_path / "m.pt", model, "aliked")
    again = load_model(tmp_path / "m.pt", "geoloftr")
    x, d = torch.rand(1, 1, 48, 64), torch.rand(1, 1, 48, 64)
    with torch.no_grad():
        a = model.encode_map(x, d)["coarse"]
        b = again.encode_map(x, d)["coarse"]
    torch.testing.assert_close(a, b)
    assert again.config.backbone == "aliked"


def test_unknown_backbone_is_a_user_error():
    with pytest.raises(UserError, match="unknown backbone 'vgg'"):
        get_config("compact", backbone="vgg")
    with pytest.raises(UserError, match="backbone_train"):
        get_config("aliked", backbone_train="some")


def test_weights_of_another_backbone_do_not_fit():
    from geoloftr.checkpoints import load_weights

    resnet = build_model("geoloftr", get_config("compact"), pretrained=False)
    with pytest.raises(UserError, match="does not fit GeoLoFTR\\(aliked\\)"):
        load_weights(build_model("geoloftr", get_config("aliked")), resnet.state_dict())


def test_a_geoloftr_made_from_a_loftr_starts_as_that_loftr():
    """The gated residual mergers (config aliked) start closed: depth changes nothing until trained."""
    from geoloftr.checkpoints import load_weights

    loftr = build_model("loftr", get_config("aliked")).eval()
    geo = build_model("geoloftr", get_config("aliked"), pretrained=False)
    left = load_weights(geo, loftr.state_dict())
    assert left and all(k.startswith(("backbone_depth.", "geo_merger_")) for k in left)
    geo.eval()
    x, d = torch.rand(1, 1, 48, 64), torch.rand(1, 1, 48, 64)
    with torch.no_grad():
        for key in ("coarse", "fine"):
            torch.testing.assert_close(geo.encode_map(x, d)[key], loftr.encode_map(x)[key])
    assert not get_config("full").merger_residual  # the paper's mergers, as the public checkpoints


def _plane_depth(rise_right: float, rise_down: float, h: int = 48, w: int = 64) -> torch.Tensor:
    """I_C of a plane whose ground rises by these metres per pixel towards the right and the bottom."""
    rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    depth = 20.0 - (rise_right * cols + rise_down * rows)
    return (depth / depth.max())[None, None]


def test_shaded_relief_lights_each_slope_from_its_side():
    """A slope facing the window's top (the light at azimuth 0) is brightest in channel 0; one facing
    the right (azimuth 90) is brighter in the 120 deg channel than in the 240 one."""
    up = shaded_relief(_plane_depth(0.0, 0.05))  # the ground falls towards the top: it faces up
    c0, c120, c240 = (up[0, k, 10:-10, 10:-10].mean() for k in range(3))
    assert c0 > c120 + 0.2 and c0 > c240 + 0.2
    right = shaded_relief(_plane_depth(-0.05, 0.0))
    assert right[0, 1].mean() > right[0, 2].mean() + 0.2


def test_shaded_relief_ignores_the_depth_scale_and_blanks_holes():
    """I_C's per-window normalisation leaves the slopes' scale arbitrary, so the relief does not depend on
    it; invalid pixels (0) stay 0 and do not brighten or darken their neighbours."""
    torch.manual_seed(0)
    depth = 0.8 + 0.05 * torch.rand(1, 1, 48, 64)
    steeper = 0.6 + 2.0 * (depth - 0.8)  # the same surface, its relief doubled
    torch.testing.assert_close(shaded_relief(depth), shaded_relief(steeper), atol=1e-4, rtol=1e-4)
    holed = depth.clone()
    holed[..., 20:28, 30:40] = 0.0
    relief = shaded_relief(holed)
    assert (relief[..., 20:28, 30:40] == 0).all()
    assert relief.min() >= 0 and relief.max() <= 1
    far = (slice(None), slice(None), slice(0, 10), slice(0, 10))
    torch.testing.assert_close(relief[far], shaded_relief(depth)[far], atol=0.05, rtol=0)


def test_relief_depth_branch_is_pretrained_frozen_and_round_trips(tmp_path):
    geo = build_model("geoloftr", get_config("aliked-relief")).train()
    assert isinstance(geo.backbone_depth, ReliefBackbone)
    blocks = geo.backbone_depth.aliked
    assert not any(p.requires_grad for p in blocks.block3.parameters())
    assert all(p.requires_grad for p in blocks.head_coarse.parameters())
    torch.testing.assert_close(blocks.block2.conv1.weight, geo.backbone.block2.conv1.weight)  # both from the wheel
    # made from a trained LoFTR of the image config, it keeps the pretrained depth blocks and starts as that LoFTR
    from geoloftr.checkpoints import load_weights

    loftr = build_model("loftr", get_config("aliked-tuned")).eval()
    left = load_weights(geo, loftr.state_dict())
    assert any(k.startswith("backbone_depth.aliked.block") for k in left)
    geo.eval()
    x, d = torch.rand(1, 1, 48, 64), 0.5 + 0.1 * torch.rand(1, 1, 48, 64)
    with torch.no_grad():
        torch.testing.assert_close(geo.encode_map(x, d)["coarse"], loftr.encode_map(x)["coarse"])
    save_checkpoint(tmp_path / "g.pt", geo, "aliked-relief")
    again = load_model(tmp_path / "g.pt", "geoloftr")
    assert again.config.depth_backbone == "aliked-relief"
    with torch.no_grad():
        torch.testing.assert_close(again.backbone_depth(d)[0], geo.backbone_depth(d)[0])


def test_sunlit_relief_is_bright_where_the_ground_faces_the_sun():
    """The relief lit by the query's sun: ground facing the sun bright, facing away dark (self-shadowed
    at a low sun), one grey channel; compass azimuth on a north-up window (90 = the right)."""
    right = _plane_depth(-0.05, 0.0)  # rises to the left: the ground faces the right (east)
    east, west = torch.tensor([[10.0, 90.0]]), torch.tensor([[10.0, 270.0]])
    lit, away = sunlit_relief(right, east), sunlit_relief(right, west)
    assert lit.shape == (1, 1, 48, 64)
    inner = (0, 0, slice(10, -10), slice(10, -10))
    assert lit[inner].mean() > 0.3 and away[inner].max() == 0
    # drawn at a product DTM's typical slope: facing a sun at EL 10 it is lit as at EL 10 + atan(0.18)
    want = math.sin(math.radians(10.0) + math.atan(SUNLIT_TYPICAL_SLOPE))
    assert lit[inner].mean().item() == pytest.approx(want, abs=5e-3)  # edges bend the RMS a little
    overhead = sunlit_relief(right, torch.tensor([[90.0, 0.0]]))
    assert overhead[inner].mean().item() == pytest.approx(math.cos(math.atan(SUNLIT_TYPICAL_SLOPE)), abs=5e-3)


def test_sunlit_depth_branch_needs_the_sun_and_uses_it(tmp_path):
    geo = build_model("geoloftr", get_config("aliked-sunlit")).eval()
    assert geo.config.needs_sun and not get_config("aliked-relief").needs_sun
    torch.manual_seed(0)
    x, d = torch.rand(2, 1, 48, 64), 0.5 + 0.1 * torch.rand(2, 1, 48, 64)
    with pytest.raises(UserError, match="query's sun"):
        geo.encode_map(x, d)
    geo.geo_merger_coarse.gate.data.fill_(1.0)  # open, so the depth branch shows in the map features
    sun = torch.tensor([[20.0, 90.0], [20.0, 90.0]])
    with torch.no_grad():
        a = geo.encode_map(x, d, sun=sun)["coarse"]
        b = geo.encode_map(x, d, sun=torch.tensor([[20.0, 270.0], [20.0, 270.0]]))["coarse"]
        batch = {"image0": x, "image1": x, "depth1": d, "sun0": sun}
        assert geo(batch)["conf_matrix"].shape[0] == 2  # the training forward takes the sun from sun0
    assert not torch.allclose(a, b)
    save_checkpoint(tmp_path / "g.pt", geo, "aliked-sunlit")
    again = load_model(tmp_path / "g.pt", "geoloftr")
    with torch.no_grad():
        torch.testing.assert_close(again.encode_map(x, d, sun=sun)["coarse"], a)


def test_unknown_depth_backbone_is_a_user_error():
    with pytest.raises(UserError, match="unknown depth_backbone 'vgg'"):
        get_config("aliked", depth_backbone="vgg")
