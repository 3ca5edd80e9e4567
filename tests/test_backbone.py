"""Image backbones: the pretrained ALIKED blocks, on LoFTR's cell convention, frozen or trained."""

from __future__ import annotations

import pytest
import torch

from geoloftr.backbone import ALIKED_COARSE_OFFSET_PX, ALIKED_FINE_OFFSET_PX, AlikedBackbone, _shift_back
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
