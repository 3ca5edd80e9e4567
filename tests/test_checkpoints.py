import argparse

import kornia.feature as KF
import pytest
import torch

from geoloftr.checkpoints import (
    load_model,
    load_public_geoloftr,
    load_public_loftr,
    load_weights,
    read_checkpoint,
    save_checkpoint,
    state_dict_from_file,
)
from geoloftr.config import get_config
from geoloftr.model import GeoLoFTR, LoFTR
from martian_cli.errors import UserError


@pytest.fixture(scope="module")
def public_loftr(tmp_path_factory):
    """A Lightning-style file with the public key names: kornia's LoFTR weights under state_dict, 'matcher.'."""
    torch.manual_seed(0)
    sd = KF.LoFTR(pretrained=None).state_dict()
    path = tmp_path_factory.mktemp("public") / "outdoor_ds.ckpt"
    torch.save({"epoch": 29, "state_dict": {f"matcher.{k}": v for k, v in sd.items()}}, path)
    return path, sd


@pytest.fixture(scope="module")
def public_geoloftr(tmp_path_factory):
    torch.manual_seed(1)
    sd = GeoLoFTR(get_config("full")).state_dict()
    path = tmp_path_factory.mktemp("public") / "geo_loftr.pth"
    torch.save({"model": {"models": {"matcher": sd}}}, path)
    return path, sd


def test_public_loftr_loads_strictly(public_loftr):
    path, sd = public_loftr
    weights = load_public_loftr(path)
    model = LoFTR(get_config("full"))
    assert load_weights(model, weights) == []
    for k, v in model.state_dict().items():
        assert torch.equal(v, sd[k]), k
    assert torch.equal(state_dict_from_file(path)["backbone.conv1.weight"], sd["backbone.conv1.weight"])


def test_public_loftr_initialises_geoloftr(public_loftr):
    path, sd = public_loftr
    torch.manual_seed(5)
    model = GeoLoFTR(get_config("full"))
    depth_before = model.backbone_depth.conv1.weight.clone()
    left = load_weights(model, load_public_loftr(path))
    assert left and all(k.startswith(("backbone_depth.", "geo_merger_coarse.", "geo_merger_fine.")) for k in left)
    assert torch.equal(model.loftr_coarse.layers[0].q_proj.weight, sd["loftr_coarse.layers.0.q_proj.weight"])
    assert torch.equal(model.backbone_depth.conv1.weight, depth_before)


def test_public_geoloftr_loads_strictly(public_geoloftr):
    path, sd = public_geoloftr
    model = GeoLoFTR(get_config("full"))
    assert load_weights(model, load_public_geoloftr(path)) == []
    assert torch.equal(model.geo_merger_fine.mlp[0].weight, sd["geo_merger_fine.mlp.0.weight"])


def test_wrong_model_or_shape_names_the_keys(public_geoloftr, public_loftr):
    with pytest.raises(UserError, match=r"keys the LoFTR lacks \(backbone_depth\."):
        load_weights(LoFTR(get_config("full")), load_public_geoloftr(public_geoloftr[0]))
    with pytest.raises(UserError, match=r"shapes differ.*backbone\.bn1\.bias \(128,\) vs \(64,\)"):
        load_weights(LoFTR(get_config("compact")), load_public_loftr(public_loftr[0]))
    # part of the Geo-LoFTR weights missing is an error, not a LoFTR initialisation
    partial = {k: v for k, v in public_geoloftr[1].items() if not k.startswith("geo_merger_fine.")}
    with pytest.raises(UserError, match=r"24 keys missing \(geo_merger_fine\."):
        load_weights(GeoLoFTR(get_config("full")), partial)


def test_not_a_checkpoint(tmp_path, public_loftr):
    with pytest.raises(UserError, match="does not exist"):
        load_public_loftr(tmp_path / "nope.ckpt")
    (tmp_path / "junk.ckpt").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="cannot|not a checkpoint"):
        load_public_loftr(tmp_path / "junk.ckpt")
    # a pickled object outside the weights_only allow-list is refused, never executed
    torch.save({"state_dict": {}, "cfg": argparse.Namespace(lr=0.008)}, tmp_path / "obj.ckpt")
    with pytest.raises(UserError, match="weights_only"):
        load_public_loftr(tmp_path / "obj.ckpt")
    with pytest.raises(UserError, match=r"\['model'\]\['models'\]\['matcher'\]"):
        load_public_geoloftr(public_loftr[0])
    with pytest.raises(UserError, match="not a mars-mbl model checkpoint"):
        load_model(public_loftr[0])


@pytest.mark.parametrize("cls", [LoFTR, GeoLoFTR])
def test_own_checkpoint_round_trip(tmp_path, cls):
    torch.manual_seed(0)
    model = cls(get_config("tiny", threshold=0.0)).eval()
    opt = torch.optim.AdamW(model.parameters())
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[8, 12])
    path = tmp_path / "runs" / "step_10.pt"
    save_checkpoint(path, model, "tiny", {"step": 10, "optimizer": opt.state_dict(), "scheduler": sched.state_dict()})
    assert [p.name for p in path.parent.iterdir()] == ["step_10.pt"]  # no temporary file left
    loaded = load_model(path)
    assert type(loaded) is cls and loaded.config == model.config and not loaded.training
    assert read_checkpoint(path)["extra"]["scheduler"]["milestones"] == {8: 1, 12: 1}
    images = {
        "image0": torch.rand(1, 1, 64, 64),
        "image1": torch.rand(1, 1, 64, 64),
        "depth1": torch.rand(1, 1, 64, 64),
    }
    with torch.no_grad():
        a, b = model(images), loaded(images)
    assert torch.equal(a["mkpts1"], b["mkpts1"])
    with pytest.raises(UserError, match="not geoloftr|not loftr"):
        load_model(path, kind="loftr" if cls is GeoLoFTR else "geoloftr")


def test_every_unloadable_file_is_one_line_naming_it(tmp_path):
    """Found by probing: a text file (KeyError) or a cut-short checkpoint (OSError) escaped as tracebacks
    from torch's weights-only unpickler; no message may pass on torch's advice to load unsafely."""
    good = tmp_path / "good.pt"
    save_checkpoint(good, LoFTR(get_config("tiny")), "tiny")
    data = good.read_bytes()
    files = {"text.pt": b"hello\n", "cut.pt": data[:len(data) // 2], "junk.pt": bytes(range(256)) * 20,
             "empty.pt": b"", "map.json": b'{"sun": {"elevation_deg": 30}}'}
    for name, content in files.items():
        (tmp_path / name).write_bytes(content)
        for load in (read_checkpoint, state_dict_from_file, load_public_loftr):
            with pytest.raises(UserError) as err:
                load(tmp_path / name)
            text = str(err.value)
            assert str(tmp_path / name) in text and "not a checkpoint torch can load safely" in text, text
            assert "\n" not in text and "weights_only set to False" not in text and "miniz" not in text, text
    torch.save({"cfg": argparse.Namespace(lr=0.008)}, tmp_path / "obj.pt")
    with pytest.raises(UserError, match=r"holds argparse\.Namespace, a class a weights-only load refuses"):
        read_checkpoint(tmp_path / "obj.pt")
