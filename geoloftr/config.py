"""Named model configurations for LoFTR and Geo-LoFTR.

`get_config("full")` is the public outdoor (MegaDepth, dual-softmax) LoFTR, the model Geo-LoFTR was
fine-tuned from; its state dict has the key names and shapes of the public checkpoints.
`get_config("compact")` is the CPU model the project trains and ships; `get_config("tiny")` is a
micro model for tests and smoke runs, not for matching.

Measured here: CPU seconds per query/map pair (one thread, time.process_time, so independent of the
other jobs sharing this 2-core machine; the 2-core wall times in shared/facts, 0.23 s and 1.4 s for
compact LoFTR, are 1.4-1.7x lower), eval mode, random images (so almost no fine matches), torch 2.13.
"joint" is `match` alone: the per-window cost once the query is encoded once and map windows are
cached. 884 fine matches add 0.26 s to compact LoFTR's 640x480 joint stage.

    config   model     parameters   320x240 pair / joint   640x480 pair / joint
    full     LoFTR       11.56 M      1.57 s / 0.32 s        9.5 s / 1.7 s
    full     GeoLoFTR    19.61 M      2.83 s / 0.33 s       12.8 s / 1.7 s
    compact  LoFTR        2.22 M      0.40 s / 0.08 s        1.9 s / 0.57 s
    compact  GeoLoFTR     4.21 M      0.64 s / 0.06 s        3.0 s / 0.55 s
    tiny     LoFTR        0.03 M      (tests only)
    tiny     GeoLoFTR     0.06 M

Geo-LoFTR's map side (second backbone and the two mergers) costs about 2.7x LoFTR's; the query side
and the joint stage are the same.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from martian_cli.errors import UserError

BACKBONES = ("resnet", "aliked")
DEPTH_BACKBONES = ("resnet", "aliked-relief", "aliked-sunlit")


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and matching settings of one LoFTR / Geo-LoFTR variant (both models share it)."""

    name: str
    # The image branch: "resnet" (LoFTR's ResNet-FPN below) or "aliked" (pretrained ALIKED-n16 blocks,
    # geoloftr.backbone), with its blocks "frozen" or trained ("all").
    backbone: str = "resnet"
    backbone_train: str = "frozen"
    # Geo-LoFTR's depth branch: "resnet" (the paper's: a ResNet-FPN of the sizes below, from scratch) or
    # "aliked-relief" (ALIKED-n16's pretrained blocks, frozen, on a shaded relief of the depth; a depth
    # branch that starts with features instead of learning them: geoloftr.backbone.ReliefBackbone), or
    # "aliked-sunlit" (the same on the relief shaded by the query's sun, which the model then needs).
    depth_backbone: str = "resnet"
    # ResNet-FPN backbone (1/8 coarse, 1/2 fine); the depth branch of Geo-LoFTR is a second copy.
    initial_dim: int = 128
    block_dims: tuple[int, int, int] = (128, 196, 256)
    # Coarse transformer on 1/8 features; `coarse_layers` repeats of ('self', 'cross').
    coarse_d: int = 256
    coarse_nhead: int = 8
    coarse_layers: int = 4
    # Fine transformer on the windows of the 1/2 features around each coarse match.
    fine_d: int = 128
    fine_nhead: int = 8
    fine_layers: int = 1
    fine_window: int = 5
    # At inference the fine heat map's logits are multiplied by this (1: LoFTR's softmax, what training
    # uses). A briefly trained model's heat map stays flat, which pulls each match towards its window's
    # centre; ours are calibrated on held-out triplets after training (mbl.bench.fine_sharpness).
    fine_sharpness: float = 1.0
    # Dual-softmax coarse matching.
    temperature: float = 0.1
    threshold: float = 0.2
    border: int = 2  # coarse cells dropped along each edge of the valid region
    # Training: share of coarse candidates sent to the fine stage, at least this many ground truth ones.
    train_coarse_percent: float = 0.3
    train_pad_num_gt_min: int = 200
    # Geo-LoFTR's mergers: False replaces the map features (the paper); True adds them through a gate
    # that starts at 0 (geoloftr.model.GeoMerger), for a Geo-LoFTR made from a trained LoFTR.
    merger_residual: bool = False
    # The public LoFTR weights were trained with the original (slightly wrong) sine frequencies.
    pos_enc_bug_fix: bool = False

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise UserError(f"config {self.name!r}: unknown backbone {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        if self.depth_backbone not in DEPTH_BACKBONES:
            raise UserError(
                f"config {self.name!r}: unknown depth_backbone {self.depth_backbone!r}; "
                f"choose one of {', '.join(DEPTH_BACKBONES)}"
            )
        if self.backbone_train not in ("frozen", "all"):
            raise UserError(f"config {self.name!r}: backbone_train {self.backbone_train!r} must be frozen or all")
        if self.block_dims[2] != self.coarse_d or self.block_dims[0] != self.fine_d:
            raise UserError(
                f"config {self.name!r}: block_dims {tuple(self.block_dims)} must end with coarse_d {self.coarse_d} "
                f"and start with fine_d {self.fine_d}"
            )
        for d, heads, what in ((self.coarse_d, self.coarse_nhead, "coarse"), (self.fine_d, self.fine_nhead, "fine")):
            if d % heads or d % 4:
                raise UserError(f"config {self.name!r}: {what} d_model {d} must divide by nhead {heads} and by 4")
        if self.fine_window % 2 == 0:
            raise UserError(f"config {self.name!r}: fine_window {self.fine_window} must be odd")
        if not self.fine_sharpness > 0:
            raise UserError(f"config {self.name!r}: fine_sharpness {self.fine_sharpness} must be > 0")

    @property
    def needs_sun(self) -> bool:
        """Whether the map side needs the query's sun (Geo-LoFTR's `aliked-sunlit` depth branch)."""
        return self.depth_backbone == "aliked-sunlit"

    def as_dict(self) -> dict:
        """Plain types only, for checkpoints loaded with torch.load(weights_only=True)."""
        d = dataclasses.asdict(self)
        d["block_dims"] = list(self.block_dims)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UserError(f"model config has unknown fields {unknown}; the checkpoint is from another version")
        return cls(**{**d, "block_dims": tuple(d.get("block_dims", cls.block_dims))})

    def kornia_dict(self) -> dict:
        """The nested dict kornia's LoFTR building blocks take."""
        return {
            "backbone_type": "ResNetFPN",
            "resolution": (8, 2),
            "fine_window_size": self.fine_window,
            "fine_concat_coarse_feat": True,
            "resnetfpn": {"initial_dim": self.initial_dim, "block_dims": list(self.block_dims)},
            "coarse": {
                "d_model": self.coarse_d,
                "nhead": self.coarse_nhead,
                "layer_names": ["self", "cross"] * self.coarse_layers,
                "attention": "linear",
            },
            "fine": {
                "d_model": self.fine_d,
                "nhead": self.fine_nhead,
                "layer_names": ["self", "cross"] * self.fine_layers,
                "attention": "linear",
            },
        }


CONFIGS: dict[str, ModelConfig] = {
    "full": ModelConfig(name="full"),
    # About 5x fewer parameters and FLOPs than `full`; trainable from scratch on a CPU in hours.
    "compact": ModelConfig(
        name="compact",
        initial_dim=64,
        block_dims=(64, 96, 128),
        coarse_d=128,
        coarse_nhead=4,
        coarse_layers=2,
        fine_d=64,
        fine_nhead=4,
        pos_enc_bug_fix=True,
    ),
    # For tests and smoke runs: small enough for 64x64 images in milliseconds.
    "tiny": ModelConfig(
        name="tiny",
        initial_dim=8,
        block_dims=(8, 12, 16),
        coarse_d=16,
        coarse_nhead=2,
        coarse_layers=1,
        fine_d=8,
        fine_nhead=2,
        border=1,
        train_pad_num_gt_min=4,
        pos_enc_bug_fix=True,
    ),
}


# `compact` with the pretrained ALIKED-n16 image branch (frozen): what 2 CPU cores can train (issue 12).
CONFIGS["aliked"] = dataclasses.replace(CONFIGS["compact"], name="aliked", backbone="aliked", merger_residual=True)
# The same model with the ALIKED blocks trained too (at `train --backbone-lr-scale` x the rate): for a
# fine-tune of an `aliked` checkpoint, whose weights it loads as they are.
CONFIGS["aliked-tuned"] = dataclasses.replace(CONFIGS["aliked"], name="aliked-tuned", backbone_train="all")
# `aliked-tuned` whose depth branch is pretrained too: ALIKED's blocks (frozen) on a shaded relief of I_C.
CONFIGS["aliked-relief"] = dataclasses.replace(CONFIGS["aliked-tuned"], name="aliked-relief", depth_backbone="aliked-relief")
# The same with the relief shaded by the query's sun: a depth input the query side can be compared with.
CONFIGS["aliked-sunlit"] = dataclasses.replace(CONFIGS["aliked-tuned"], name="aliked-sunlit", depth_backbone="aliked-sunlit")


def get_config(name: str, **overrides) -> ModelConfig:
    """The named configuration with `overrides` applied, e.g. get_config("compact", threshold=0.5)."""
    if name not in CONFIGS:
        raise UserError(f"unknown model config {name!r}; choose one of {', '.join(CONFIGS)}")
    known = {f.name for f in dataclasses.fields(ModelConfig)} - {"name"}
    bad = sorted(set(overrides) - known)
    if bad:
        raise UserError(f"unknown model config field(s) {bad}; known: {', '.join(sorted(known))}")
    if "block_dims" in overrides:
        overrides["block_dims"] = tuple(overrides["block_dims"])
    return dataclasses.replace(CONFIGS[name], **overrides)
