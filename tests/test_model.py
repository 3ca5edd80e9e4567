import io

import kornia.feature as KF
import pytest
import torch

from geoloftr.config import get_config
from geoloftr.model import GeoLoFTR, LoFTR, build_model, coarse_cell_pixels
from geoloftr.preprocess import normalize_depth
from martian_cli.errors import UserError

H, W = 64, 96


@pytest.fixture
def cfg():
    # threshold 0: random weights give near-uniform confidences, and the tests need matches
    return get_config("tiny", threshold=0.0)


@pytest.fixture(params=["loftr", "geoloftr"])
def model(request, cfg):
    torch.manual_seed(0)
    return build_model(request.param, cfg).eval()


@pytest.fixture
def pair():
    g = torch.Generator().manual_seed(1)
    return {
        "image0": torch.rand(2, 1, H, W, generator=g),
        "image1": torch.rand(2, 1, H, W, generator=g),
        "depth1": torch.from_numpy(normalize_depth((torch.rand(2, 1, H, W, generator=g) * 50 + 100).numpy())),
    }


def test_config_names():
    assert get_config("full").coarse_d == 256
    assert get_config("compact", threshold=0.5).threshold == 0.5
    with pytest.raises(UserError, match="unknown model config 'huge'"):
        get_config("huge")
    with pytest.raises(UserError, match="unknown model config field"):
        get_config("compact", widht=3)
    with pytest.raises(UserError, match="block_dims"):
        get_config("compact", coarse_d=96)
    with pytest.raises(UserError, match="unknown model"):
        build_model("superglue", get_config("tiny"))


def test_full_matches_public_layout():
    """Key names and shapes of the public outdoor LoFTR (kornia uses the same), 11.56 M / 19.61 M parameters."""
    full = get_config("full")
    ours = {k: tuple(v.shape) for k, v in LoFTR(full).state_dict().items()}
    public = {k: tuple(v.shape) for k, v in KF.LoFTR(pretrained=None).state_dict().items()}
    assert ours == public
    geo = GeoLoFTR(full)
    extra = {k.split(".")[0] for k in geo.state_dict()} - {k.split(".")[0] for k in ours}
    assert extra == {"backbone_depth", "geo_merger_coarse", "geo_merger_fine"}
    assert {k.split(".")[1] for k in geo.state_dict() if k.startswith("geo_merger_fine.")} == {
        "encoder_layer_cross_1",
        "encoder_layer_cross_2",
        "mlp",
        "norm",
    }
    assert sum(p.numel() for p in LoFTR(full).parameters()) == 11_561_456
    assert abs(sum(p.numel() for p in geo.parameters()) - 19.6e6) < 0.1e6


def test_same_matches_as_kornia_loftr(cfg, pair):
    """With the same weights our LoFTR returns kornia's (the reference implementation's) matches."""
    torch.manual_seed(0)
    ours = LoFTR(cfg).eval()
    kcfg = cfg.kornia_dict()
    kcfg["coarse"]["temp_bug_fix"] = cfg.pos_enc_bug_fix
    kcfg["match_coarse"] = {
        "thr": cfg.threshold,
        "border_rm": cfg.border,
        "match_type": "dual_softmax",
        "dsmax_temperature": cfg.temperature,
        "train_coarse_percent": cfg.train_coarse_percent,
        "train_pad_num_gt_min": cfg.train_pad_num_gt_min,
    }
    ref = KF.LoFTR(pretrained=None, config=kcfg).eval()
    ref.load_state_dict(ours.state_dict())
    with torch.no_grad():
        out = ours(pair)
        exp = ref({"image0": pair["image0"], "image1": pair["image1"]})
    assert len(out["mkpts0"]) > 10
    torch.testing.assert_close(out["mkpts0"], exp["keypoints0"])
    torch.testing.assert_close(out["mkpts1"], exp["keypoints1"], atol=1e-4, rtol=0)
    torch.testing.assert_close(out["mconf"], exp["confidence"])
    torch.testing.assert_close(out["b_ids"], exp["batch_indexes"])


def _assert_same(a, b):
    for k in ("mkpts0", "mkpts1", "mconf", "b_ids", "conf_matrix"):
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-5)


def test_split_equals_forward(model, pair):
    mask1 = torch.ones(2, H, W, dtype=torch.bool)
    mask1[1, :, 72:] = False  # second window padded on the right
    batch = {**pair, "mask1": mask1}
    with torch.no_grad():
        out = model(batch)
        q = model.encode_query(pair["image0"])
        m = model.encode_map(pair["image1"], pair["depth1"], mask1)
        split = model.match(q, m)
    assert len(out["mkpts0"]) > 0
    _assert_same(out, split)
    assert out["conf_matrix"].shape == (2, (H // 8) * (W // 8), (H // 8) * (W // 8))
    # matches stay inside the valid region, off its border
    pad = out["b_ids"] == 1
    assert (out["mkpts1"][pad, 0] < 72 - 8 * model.config.border).all()
    assert (out["mkpts1"] >= 0).all() and (out["mkpts0"] >= 0).all()


def test_map_features_cache_to_disk(model, pair):
    """Map features are tensors only: torch.save + load(weights_only=True) gives the same matches."""
    with torch.no_grad():
        q = model.encode_query(pair["image0"])
        m = model.encode_map(pair["image1"], pair["depth1"], torch.ones(2, H, W, dtype=torch.bool))
        buf = io.BytesIO()
        torch.save(m, buf)
        buf.seek(0)
        cached = torch.load(buf, weights_only=True)
        assert all(isinstance(v, torch.Tensor) for v in cached.values())
        _assert_same(model.match(q, m), model.match(q, cached))


def test_one_query_against_many_windows(model, pair):
    with torch.no_grad():
        q1 = model.encode_query(pair["image0"][:1])
        qb = model.encode_query(pair["image0"][:1].expand(2, -1, -1, -1))
        m = model.encode_map(pair["image1"], pair["depth1"])
        _assert_same(model.match(q1, m), model.match(qb, m))
        with pytest.raises(UserError, match="query batch 2 does not match map batch 3"):
            model.match(
                qb, model.encode_map(pair["image1"][:1].expand(3, -1, -1, -1), pair["depth1"][:1].expand(3, -1, -1, -1))
            )


def test_bad_inputs(model, pair):
    with pytest.raises(UserError, match="multiples of 8"):
        model.encode_query(torch.rand(1, 1, 60, 64))
    with pytest.raises(UserError, match="grayscale"):
        model.encode_query(torch.rand(1, 3, 64, 64))
    with pytest.raises(UserError, match="mask has shape"):
        model.encode_query(torch.rand(1, 1, 64, 64), torch.ones(1, 32, 32, dtype=torch.bool))
    if model.kind == "geoloftr":
        with pytest.raises(UserError, match="needs the map window's depth"):
            model.encode_map(pair["image1"])
        with pytest.raises(UserError, match="map depth has shape"):
            model.encode_map(pair["image1"], pair["depth1"][:, :, :32])


def test_different_sizes_and_empty_matches(cfg):
    torch.manual_seed(0)
    model = GeoLoFTR(get_config("tiny", threshold=0.99)).eval()
    with torch.no_grad():
        out = model(
            {"image0": torch.rand(1, 1, 48, 64), "image1": torch.rand(1, 1, 80, 96), "depth1": torch.rand(1, 1, 80, 96)}
        )
    assert out["mkpts0"].shape == (0, 2) and out["mkpts1"].shape == (0, 2) and out["expec_f"].shape == (0, 3)
    assert out["conf_matrix"].shape == (1, 6 * 8, 10 * 12)


def test_keypoints_in_pixel_frame(model, pair):
    """Query keypoints sit on the 8-px cell grid; window keypoints within 4 px of their cell."""
    with torch.no_grad():
        out = model(pair)
    grid0 = coarse_cell_pixels(out["hw0_c"])
    assert (out["mkpts0"][:, None] == grid0[None]).all(-1).any(1).all()
    cell1 = coarse_cell_pixels(out["hw1_c"])[out["fine_j_ids"]]
    assert ((out["mkpts1"] - cell1).abs() <= 4 + 1e-5).all()


def test_nan_depth_given_straight_to_the_model_is_never_propagated():
    model = GeoLoFTR(get_config("tiny")).eval()
    with torch.no_grad():
        m = model.encode_map(torch.rand(1, 1, 64, 64), torch.full((1, 1, 64, 64), float("nan")))
    assert all(torch.isfinite(v).all() for v in m.values())


def test_training_mode_needs_ground_truth(cfg, pair):
    model = GeoLoFTR(cfg).train()
    with pytest.raises(ValueError, match="ground truth"):
        model(pair)
    spv = {
        "spv_b_ids": torch.tensor([0, 1]),
        "spv_i_ids": torch.tensor([20, 21]),
        "spv_j_ids": torch.tensor([20, 22]),
    }
    out = model({**pair, **spv})
    # the fine stage sees the predictions and ground-truth pads
    n = len(out["mkpts0"])
    assert len(out["fine_b_ids"]) > n and len(out["expec_f"]) == len(out["fine_b_ids"])
    assert set(out["fine_j_ids"][n:].tolist()) <= {20, 22}


def test_geoloftr_map_features_depend_on_depth(cfg, pair):
    torch.manual_seed(0)
    geo = GeoLoFTR(cfg).eval()
    with torch.no_grad():
        a = geo.encode_map(pair["image1"], pair["depth1"])
        b = geo.encode_map(pair["image1"], pair["depth1"].flip(-1))
        plain = LoFTR(cfg).eval().encode_map(pair["image1"], pair["depth1"])
    assert not torch.allclose(a["coarse"], b["coarse"]) and not torch.allclose(a["fine"], b["fine"])
    assert a["coarse"].shape == plain["coarse"].shape and a["fine"].shape == plain["fine"].shape


def test_autocast_keeps_confidences_and_keypoints_float32(model, pair):
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(pair)
    for k in ("conf_matrix", "expec_f", "mkpts0", "mkpts1", "mconf"):
        assert out[k].dtype == torch.float32, k
    assert len(out["mkpts0"]) > 0


def test_fine_sharpness_moves_matches_off_the_window_centre_at_inference_only():
    """A sharper fine heat map gives offsets of larger magnitude in eval mode and changes nothing in
    training; a non-positive sharpness is refused."""
    from geoloftr.model import FineMatching

    torch.manual_seed(0)
    w0, w1 = torch.randn(50, 25, 8), torch.randn(50, 25, 8)
    flat, sharp = FineMatching(5).eval(), FineMatching(5, 4.0).eval()
    r0, r1 = flat(w0, w1), sharp(w0, w1)
    assert (r1[:, :2].norm(dim=1) > r0[:, :2].norm(dim=1)).float().mean() > 0.9
    assert torch.equal(sharp.train()(w0, w1), flat.train()(w0, w1))
    with pytest.raises(UserError, match="fine_sharpness"):
        get_config("tiny", fine_sharpness=0.0)
