"""LoFTR and Geo-LoFTR, split into a map side, a query side and a joint matching stage.

Both take grayscale images in 0..1 as [B, 1, H, W] with H and W multiples of 8. Geo-LoFTR also takes
the map window's depth normalised by its own maximum (`geoloftr.preprocess`), encoded by a second
backbone (`backbone_depth`: the paper's ResNet-FPN, or pretrained blocks on a shaded relief) and merged
into the map features at the coarse (1/8) and fine (1/2) levels by `GeoMerger`: two cross-attention layers (map attends to depth, depth attends to map),
concatenated, then a feed-forward net and LayerNorm. The rest is LoFTR: coarse transformer,
dual-softmax mutual-nearest-neighbour matching, fine transformer on 5x5 windows of the 1/2 features,
and a sub-pixel expectation with its standard deviation.

Split API (localization encodes a query once and each map window once, then matches):

    q = model.encode_query(image0, mask0)          # query side: backbone + position encoding
    m = model.encode_map(image1, depth1, mask1)    # map side: backbones, mergers, position encoding
    out = model.match(q, m)                        # joint stage; a batch-1 query meets B windows

`forward({"image0", "image1", "depth1", "mask0", "mask1"})` is exactly `match(encode_query, encode_map)`.

Pixel frame: (0, 0) is the centre of the top-left pixel (as in martian_cli.frames). A coarse cell
(col, row) sits on pixel (8 col, 8 row): every stride-2 convolution of the backbone has a centred
kernel. The query keypoints `mkpts0` are these cell positions; the map keypoints `mkpts1` are the
matched cell's position plus the fine offset (at most 4 px along each axis).

Masks are [B, H, W] bool, True where the image is valid, padding at the right and bottom; a coarse
cell takes the value of the pixel it sits on, and the matching border is measured from the valid
region.

Module names follow the public checkpoints, so their state dicts load directly (geoloftr.checkpoints).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.feature.loftr.loftr_module import FinePreprocess, LocalFeatureTransformer
from kornia.feature.loftr.loftr_module.transformer import LoFTREncoderLayer
from kornia.feature.loftr.utils.position_encoding import PositionEncodingSine
from torch import Tensor, nn

from martian_cli.errors import UserError

from .backbone import depth_backbone, image_backbone
from .config import ModelConfig

STRIDE_C = 8  # pixels per coarse cell
STRIDE_F = 2  # pixels per fine cell


def _check_image(image: Tensor, what: str) -> None:
    if image.dim() != 4 or image.shape[1] != 1:
        raise UserError(f"{what} must be [B, 1, H, W] grayscale, got shape {tuple(image.shape)}")
    h, w = image.shape[2:]
    if h % STRIDE_C or w % STRIDE_C or h == 0 or w == 0:
        raise UserError(
            f"{what} is {w}x{h} px; width and height must be positive multiples of 8 (pad it and pass a mask)"
        )


def _check_mask(mask: Tensor | None, image: Tensor, what: str) -> Tensor | None:
    if mask is None:
        return None
    if mask.shape != (image.shape[0], *image.shape[2:]):
        raise UserError(f"{what} mask has shape {tuple(mask.shape)}, expected {(image.shape[0], *image.shape[2:])}")
    return mask.bool()


def _tokens(feat: Tensor) -> Tensor:
    """[B, C, h, w] -> [B, h*w, C], row-major cells."""
    return feat.flatten(2).transpose(1, 2).contiguous()


def _unflatten(tokens: Tensor, hw: tuple[int, int]) -> Tensor:
    """[B, h*w, C] -> [B, C, h, w]."""
    return tokens.transpose(1, 2).reshape(tokens.shape[0], tokens.shape[2], *hw)


class GeoMerger(nn.Module):
    """Merge map features with depth features: G(CrossAttn(map, depth) ++ CrossAttn(depth, map)).

    `residual`: map + gate * G(...) with the gate a learned scalar starting at 0, so a Geo-LoFTR made
    from a trained LoFTR (`train --init`) starts as that LoFTR and learns how much depth to take in;
    the paper's merger (and the public checkpoints) replace the map features by G(...)."""

    def __init__(self, d_model: int, nhead: int, residual: bool = False):
        super().__init__()
        self.encoder_layer_cross_1 = LoFTREncoderLayer(d_model, nhead, "linear")  # map queries depth
        self.encoder_layer_cross_2 = LoFTREncoderLayer(d_model, nhead, "linear")  # depth queries map
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(2 * d_model, d_model, bias=False),
        )
        self.norm = nn.LayerNorm(d_model)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        self.gate = nn.Parameter(torch.zeros(1)) if residual else None

    def forward(self, feat: Tensor, depth: Tensor, mask: Tensor | None = None,
                ungated: Tensor | None = None) -> Tensor:
        """Tokens [B, N, d] of the map and of its depth (same cells) -> merged tokens [B, N, d]; the windows
        flagged in `ungated` [B] (bool) get the merged tokens alone, as without a gate."""
        a = self.encoder_layer_cross_1(feat, depth, mask, mask)
        b = self.encoder_layer_cross_2(depth, feat, mask, mask)
        merged = self.norm(self.mlp(torch.cat([a, b], dim=-1)))
        if self.gate is None:
            return merged
        gated = feat + self.gate * merged
        return gated if ungated is None else torch.where(ungated.view(-1, 1, 1), merged, gated)


class LoFTR(nn.Module):
    """LoFTR (Sun et al. 2021) with the public outdoor model's module names, split for caching."""

    kind = "loftr"

    def __init__(self, config: ModelConfig, pretrained: bool = True):
        super().__init__()
        self.config = config
        kcfg = config.kornia_dict()
        self.backbone = image_backbone(config, pretrained)
        self.pos_encoding = PositionEncodingSine(config.coarse_d, temp_bug_fix=config.pos_enc_bug_fix)
        self.loftr_coarse = LocalFeatureTransformer(kcfg["coarse"])
        self.coarse_matching = CoarseMatching(config)
        self.fine_preprocess = FinePreprocess(kcfg)
        self.loftr_fine = LocalFeatureTransformer(kcfg["fine"])
        self.fine_matching = FineMatching(config.fine_window, config.fine_sharpness)

    # -- the two sides ------------------------------------------------------------------------
    @staticmethod
    def _side(image: Tensor, mask: Tensor | None, what: str) -> tuple[Tensor | None, Tensor | None]:
        """Checked image mask and its coarse mask (a cell takes the value of the pixel it sits on)."""
        _check_image(image, what)
        mask = _check_mask(mask, image, what)
        return mask, None if mask is None else mask[:, ::STRIDE_C, ::STRIDE_C].contiguous()

    def _encode(self, image: Tensor, mask: Tensor | None, what: str) -> dict[str, Tensor]:
        _, mask_c = self._side(image, mask, what)
        feat_c, feat_f = self.backbone(image)
        feats = {"coarse": self.pos_encoding(feat_c), "fine": feat_f}
        if mask_c is not None:
            feats["mask_c"] = mask_c
        return feats

    def encode_query(self, image: Tensor, mask: Tensor | None = None) -> dict[str, Tensor]:
        """Query side: {'coarse': [B, Cc, H/8, W/8] position-encoded, 'fine': [B, Cf, H/2, W/2], 'mask_c'?}."""
        return self._encode(image, mask, "query image")

    def encode_map(self, image: Tensor, depth: Tensor | None = None, mask: Tensor | None = None,
                   depth_only: Tensor | None = None, sun: Tensor | None = None) -> dict[str, Tensor]:
        """Map side, same layout as `encode_query` (LoFTR ignores `depth`, `depth_only` and `sun`)."""
        return self._encode(image, mask, "map image")

    # -- joint stage ----------------------------------------------------------------------------
    def match(
        self, query_feats: dict[str, Tensor], map_feats: dict[str, Tensor], supervision: dict | None = None
    ) -> dict:
        """Match query features against B map windows.

        Returns the matches: 'mkpts0' [N, 2] query pixels, 'mkpts1' [N, 2] map-window pixels, 'mconf' [N]
        coarse confidence, 'b_ids' [N] window index; and for the losses: 'conf_matrix' [B, L0, L1],
        'expec_f' [M, 3] (fine offset x, y normalised by the window radius, and its std), the refined
        coarse pairs 'fine_b_ids', 'fine_i_ids', 'fine_j_ids' [M] (the first N are the matches), and the
        coarse grid sizes 'hw0_c', 'hw1_c', the window radius 'fine_radius_px' (offset 1.0 in pixels),
        and the coarse masks 'mask0_c', 'mask1_c' (None without masks). In training mode `supervision`
        must hold the ground truth coarse pairs 'spv_b_ids', 'spv_i_ids', 'spv_j_ids' (geoloftr.losses);
        some of them are refined as well (rows N..M of the fine outputs) so the fine stage learns from
        the start.
        """
        c0, f0, m0 = query_feats["coarse"], query_feats["fine"], query_feats.get("mask_c")
        c1, f1, m1 = map_feats["coarse"], map_feats["fine"], map_feats.get("mask_c")
        n = c1.shape[0]
        if c0.shape[0] == 1 and n > 1:  # one query against many windows
            c0, f0 = c0.expand(n, -1, -1, -1), f0.expand(n, -1, -1, -1)
            m0 = None if m0 is None else m0.expand(n, -1, -1)
        if c0.shape[0] != n:
            raise UserError(f"query batch {c0.shape[0]} does not match map batch {n}; use batch 1 or {n} for the query")
        if self.training and supervision is None:
            raise ValueError("a model in training mode needs ground truth (spv_*); call model.eval() for inference")
        hw0, hw1 = tuple(c0.shape[2:]), tuple(c1.shape[2:])
        # a mask on one side only: the other side is all valid
        if (m0 is None) != (m1 is None):
            m0 = torch.ones(n, *hw0, dtype=torch.bool, device=c0.device) if m0 is None else m0
            m1 = torch.ones(n, *hw1, dtype=torch.bool, device=c1.device) if m1 is None else m1
        t0_mask = None if m0 is None else m0.flatten(1)
        t1_mask = None if m1 is None else m1.flatten(1)

        t0, t1 = self.loftr_coarse(_tokens(c0), _tokens(c1), t0_mask, t1_mask)
        coarse = self.coarse_matching(t0, t1, m0, m1, hw0, hw1, supervision if self.training else None)
        b_ids, i_ids, j_ids = coarse["b_ids"], coarse["i_ids"], coarse["j_ids"]

        data = {"b_ids": b_ids, "i_ids": i_ids, "j_ids": j_ids, "stride_c": STRIDE_C, "stride_f": STRIDE_F}
        w0, w1 = self.fine_preprocess(f0, f1, t0, t1, data)
        if w0.shape[0]:
            w0, w1 = self.loftr_fine(w0, w1)
        expec_f = self.fine_matching(w0, w1)

        n_pred = coarse["n_pred"]
        pts0 = _cell_pixels(i_ids[:n_pred], hw0[1], torch.float32)
        pts1 = _cell_pixels(j_ids[:n_pred], hw1[1], torch.float32)
        radius_px = (self.config.fine_window // 2) * STRIDE_F
        return {
            "mkpts0": pts0,
            "mkpts1": pts1 + expec_f[:n_pred, :2].detach() * radius_px,
            "mconf": coarse["mconf"][:n_pred],
            "b_ids": b_ids[:n_pred],
            "conf_matrix": coarse["conf_matrix"],
            "expec_f": expec_f,
            "fine_b_ids": b_ids,
            "fine_i_ids": i_ids,
            "fine_j_ids": j_ids,
            "hw0_c": hw0,
            "hw1_c": hw1,
            "fine_radius_px": radius_px,
            "mask0_c": m0,
            "mask1_c": m1,
        }

    def forward(self, batch: dict) -> dict:
        """batch: image0 (query), image1 (map window), depth1 (Geo-LoFTR), optional mask0, mask1, spv_*, and
        sun0 [B, 2] (the query's sun, elevation and compass azimuth in degrees) for a sun-lit depth branch."""
        query = self.encode_query(batch["image0"], batch.get("mask0"))
        window = self.encode_map(batch["image1"], batch.get("depth1"), batch.get("mask1"), batch.get("depth_only1"),
                                 batch.get("sun0"))
        return self.match(query, window, batch)


class GeoLoFTR(LoFTR):
    """Geo-LoFTR (arXiv 2502.09795): LoFTR whose map features are merged with map-depth features."""

    kind = "geoloftr"

    def __init__(self, config: ModelConfig, pretrained: bool = True):
        super().__init__(config, pretrained)
        self.backbone_depth = depth_backbone(config, pretrained)
        self.geo_merger_coarse = GeoMerger(config.coarse_d, config.coarse_nhead, config.merger_residual)
        self.geo_merger_fine = GeoMerger(config.fine_d, config.fine_nhead, config.merger_residual)

    def encode_map(self, image: Tensor, depth: Tensor | None = None, mask: Tensor | None = None,
                   depth_only: Tensor | None = None, sun: Tensor | None = None) -> dict[str, Tensor]:
        """Map side: both backbones, coarse merger on position-encoded features, fine merger on 1/2 features;
        windows flagged in `depth_only` [B] (training, image blanked) pass the mergers ungated; `sun` [B, 2]
        the query's sun, for a depth branch that shades the depth by it (`config.needs_sun`)."""
        mask, mask_c = self._side(image, mask, "map image")
        if depth is None:
            raise UserError("Geo-LoFTR needs the map window's depth (normalised by its maximum) beside the map image")
        if depth.shape != image.shape:
            raise UserError(f"map depth has shape {tuple(depth.shape)}, expected the map image's {tuple(image.shape)}")
        feat_c, feat_f = self.backbone(image)
        depth = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
        dep_c, dep_f = self.backbone_depth(depth, sun) if self.config.needs_sun else self.backbone_depth(depth)
        mask_f = None if mask is None else mask[:, ::STRIDE_F, ::STRIDE_F].flatten(1)
        coarse = self.geo_merger_coarse(
            _tokens(self.pos_encoding(feat_c)),
            _tokens(self.pos_encoding(dep_c)),
            None if mask_c is None else mask_c.flatten(1),
            depth_only,
        )
        fine = self.geo_merger_fine(_tokens(feat_f), _tokens(dep_f), mask_f, depth_only)
        feats = {"coarse": _unflatten(coarse, feat_c.shape[2:]), "fine": _unflatten(fine, feat_f.shape[2:])}
        if mask_c is not None:
            feats["mask_c"] = mask_c
        return feats


MODELS: dict[str, type[LoFTR]] = {"loftr": LoFTR, "geoloftr": GeoLoFTR}


def build_model(kind: str, config: ModelConfig, pretrained: bool = True) -> LoFTR:
    """'loftr' or 'geoloftr' with `config`, randomly initialised but for a pretrained image backbone
    (`pretrained=False` skips reading its file: a checkpoint is about to replace every weight)."""
    if kind not in MODELS:
        raise UserError(f"unknown model {kind!r}; choose one of {', '.join(MODELS)}")
    return MODELS[kind](config, pretrained)


def _at_least_float32(x: Tensor) -> Tensor:
    return x.to(torch.promote_types(x.dtype, torch.float32))


def _cell_pixels(ids: Tensor, width_c: int, dtype: torch.dtype) -> Tensor:
    """Row-major coarse cell ids -> pixel positions (x, y) of the cells, [N, 2]."""
    return torch.stack([ids % width_c, ids // width_c], dim=1).to(dtype) * STRIDE_C


def coarse_cell_pixels(hw_c: tuple[int, int], device=None, dtype=torch.float32) -> Tensor:
    """Pixel positions (x, y) of all cells of an h x w coarse grid, row-major [h*w, 2]: where to warp for GT."""
    ids = torch.arange(hw_c[0] * hw_c[1], device=device)
    return _cell_pixels(ids, hw_c[1], dtype)


class CoarseMatching(nn.Module):
    """Dual-softmax confidence, then mutual nearest neighbours above a threshold, off the border."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.temperature = config.temperature
        self.threshold = config.threshold
        self.border = config.border
        self.train_percent = config.train_coarse_percent
        self.train_pad_min = config.train_pad_num_gt_min

    def forward(self, t0, t1, m0, m1, hw0, hw1, supervision=None) -> dict:
        """Tokens [B, L, C], [B, S, C]; coarse masks [B, h, w] or None. See LoFTR.match for the outputs."""
        c = t0.shape[-1]
        # softmax in float32 even under autocast: the confidence is thresholded (0.2 here, 0.95 in localize)
        sim = _at_least_float32(torch.einsum("blc,bsc->bls", t0, t1)) / (c * self.temperature)
        valid = None
        if m0 is not None:
            valid = m0.flatten(1)[:, :, None] & m1.flatten(1)[:, None, :]
            # a finite fill keeps fully masked rows NaN-free; they are zeroed below
            sim = sim.masked_fill(~valid, torch.finfo(sim.dtype).min / 2)
        conf = F.softmax(sim, 1) * F.softmax(sim, 2)
        if valid is not None:
            conf = conf.masked_fill(~valid, 0.0)

        b_ids, i_ids, j_ids, mconf = self._mutual_matches(conf.detach(), m0, m1, hw0, hw1)
        n_pred = len(b_ids)
        if supervision is not None:
            b_ids, i_ids, j_ids, mconf, n_pred = self._training_pairs(
                b_ids, i_ids, j_ids, mconf, supervision, m0, m1, conf.shape
            )
        return {"conf_matrix": conf, "b_ids": b_ids, "i_ids": i_ids, "j_ids": j_ids, "mconf": mconf, "n_pred": n_pred}

    def _mutual_matches(self, conf, m0, m1, hw0, hw1):
        row_max, j_best = conf.max(dim=2)
        col_max = conf.amax(dim=1)
        keep = (row_max > self.threshold) & (torch.gather(col_max, 1, j_best) == row_max)
        keep &= _off_border(m0, hw0, self.border, conf.shape[0], conf.device)
        keep &= torch.gather(_off_border(m1, hw1, self.border, conf.shape[0], conf.device), 1, j_best)
        b_ids, i_ids = torch.where(keep)
        return b_ids, i_ids, j_best[b_ids, i_ids], row_max[b_ids, i_ids]

    def _training_pairs(self, b_ids, i_ids, j_ids, mconf, spv, m0, m1, shape):
        """A share of the candidates for the fine stage: a random subset of predictions, padded with GT pairs."""
        for key in ("spv_b_ids", "spv_i_ids", "spv_j_ids"):
            if key not in spv:
                raise ValueError(f"training needs ground truth {key!r} (geoloftr.losses builds it)")
        bs, L, S = shape
        if m0 is None:
            candidates = bs * min(L, S)
        else:
            candidates = int(torch.minimum(m0.flatten(1).sum(1), m1.flatten(1).sum(1)).sum())
        n_train = max(int(candidates * self.train_percent), 1)
        n_gt_avail = len(spv["spv_b_ids"])
        pad_min = min(self.train_pad_min, n_train // 2) if n_gt_avail else 0
        device = b_ids.device
        n_pred = min(len(b_ids), n_train - pad_min)
        pick = torch.randperm(len(b_ids), device=device)[:n_pred]
        n_pad = max(n_train - n_pred, pad_min) if n_gt_avail else 0
        pad = torch.randint(max(n_gt_avail, 1), (n_pad,), device=device)  # with replacement, as LoFTR
        zero = torch.zeros(n_pad, dtype=mconf.dtype, device=device)
        return (
            torch.cat([b_ids[pick], spv["spv_b_ids"].to(device)[pad]]),
            torch.cat([i_ids[pick], spv["spv_i_ids"].to(device)[pad]]),
            torch.cat([j_ids[pick], spv["spv_j_ids"].to(device)[pad]]),
            torch.cat([mconf[pick], zero]),
            n_pred,
        )


def _off_border(mask_c: Tensor | None, hw: tuple[int, int], border: int, bs: int, device) -> Tensor:
    """[B, h*w] cells at least `border` cells inside the valid region (the whole grid without a mask)."""
    h, w = hw
    rows = torch.arange(h, device=device)[None, :, None]
    cols = torch.arange(w, device=device)[None, None, :]
    if mask_c is None:
        h_end = torch.full((bs, 1, 1), h, device=device)
        w_end = torch.full((bs, 1, 1), w, device=device)
        inside = torch.ones(bs, h, w, dtype=torch.bool, device=device)
    else:
        # padding is at the right and bottom: the valid extent is the longest valid column / row
        h_end = mask_c.sum(1).amax(-1).view(bs, 1, 1)
        w_end = mask_c.sum(2).amax(-1).view(bs, 1, 1)
        inside = mask_c
    keep = inside & (rows >= border) & (cols >= border) & (rows < h_end - border) & (cols < w_end - border)
    return keep.reshape(bs, h * w)


class FineMatching(nn.Module):
    """Sub-pixel offset of each match: expectation of the query centre's similarity heat map over the window."""

    def __init__(self, window: int, sharpness: float = 1.0):
        super().__init__()
        self.window = window
        self.sharpness = sharpness  # at inference only (ModelConfig.fine_sharpness)
        # normalised window coordinates (x, y) in -1..1, row-major like the unfolded windows
        lin = torch.linspace(-1.0, 1.0, window)
        grid = torch.stack(torch.meshgrid(lin, lin, indexing="xy"), dim=-1).reshape(-1, 2)
        self.register_buffer("grid", grid, persistent=False)

    def forward(self, w0: Tensor, w1: Tensor) -> Tensor:
        """Windows [M, W*W, C] -> [M, 3]: offset (x, y) in units of the window radius, and its std."""
        m, ww, c = w1.shape
        if m == 0:
            return _at_least_float32(w1.new_zeros(0, 3))
        centre = w0[:, ww // 2]
        # float32 even under autocast: the offsets become pixel coordinates
        scale = (1.0 if self.training else self.sharpness) / c**0.5
        heat = F.softmax(_at_least_float32(torch.einsum("mc,mrc->mr", centre, w1)) * scale, dim=1)[..., None]
        grid = self.grid.to(heat.dtype)
        mean = (heat * grid).sum(1)  # elementwise: autocast would lower a matmul
        var = (heat * grid**2).sum(1) - mean**2
        std = var.clamp_min(1e-10).sqrt().sum(-1)
        return torch.cat([mean, std[:, None]], dim=1)
