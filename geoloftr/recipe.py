"""What a training run is: its settings (`TrainConfig`), which parameters learn at which rate
(`param_groups`), the learning-rate schedule (`lr_factor`) and the map-image dropout
(`drop_map_images`). The loop that carries it out is geoloftr.train."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from martian_cli.errors import UserError

from .checkpoints import GEO_PREFIXES
from .config import CONFIGS, get_config
from .triplet_dataset import DEPTH_INPUTS

# The public outdoor LoFTR decays by 0.5 at epochs 8, 12, 16, 20, 24 of 30: the same fractions of the run.
STEP_MILESTONES = (8 / 30, 12 / 30, 16 / 30, 20 / 30, 24 / 30)


@dataclass
class TrainConfig:
    """Settings of one run (`mars-mbl train` options); the units are in the comments."""

    triplets: str  # folder made by `mars-mbl make-triplets`
    out: str  # run folder: last.pt, best.pt, metrics.csv
    model: str = "geoloftr"  # 'geoloftr' | 'loftr'
    config: str = "compact"  # named model config (geoloftr.config): compact, full, tiny
    init: str | None = None  # public LoFTR / Geo-LoFTR file or one of ours to start from
    steps: int = 2000  # optimizer steps in total
    batch: int = 4  # triplets per step and process
    lr: float = 2e-4  # peak learning rate (Geo-LoFTR's fine-tuning rate)
    # x lr for Geo-LoFTR's depth branch and mergers: a Geo-LoFTR made from a trained LoFTR must grow them
    # from nothing in a fine-tune's few steps (Adam moves a weight about lr per step, so a gate at lr 3e-4
    # opens by 0.03 in 100 steps); their gates are also kept out of weight decay
    geo_lr_scale: float = 1.0
    # fraction of training map windows shown to Geo-LoFTR by their depth alone (image blanked): the
    # gated mergers of a Geo-LoFTR made from a LoFTR otherwise stay closed where cells are matched, as
    # the image already explains the training loss; a blank map image forces matching through depth
    map_image_dropout: float = 0.0
    # those windows bypass the gates (their map features are the mergers' output alone): a gate that starts
    # closed scales its depth branch's gradient by its own value, so the branch never learns to help and
    # the gate never opens (docs/models.md, session 9); off: the blanked windows stay gated (stage 3)
    ungated_dropout: bool = False
    # Geo-LoFTR's depth I_C (geoloftr.triplet_dataset.DEPTH_INPUTS): the product DTM's, or the true
    # surface's, an oracle that measures what a DTM resolving every rock would buy (never for flight)
    depth_input: str = "product"
    # peak rate of the mergers' scalar gates (None: the depth branch's): a gate that starts closed must
    # travel O(1), and Adam moves it about its rate per step
    gate_lr: float | None = None
    # x lr for ALIKED's pretrained blocks when the config trains them (`aliked-tuned`): pretrained
    # features should move slower than the heads and transformers that learn from scratch
    backbone_lr_scale: float = 1.0
    weight_decay: float = 0.1
    warmup: int | None = None  # linear warm-up steps; None: min(1875, steps // 20)
    decay: str = "cosine"  # 'cosine' (to 0 at the last step) or 'step' (x0.5 at the public milestones)
    clip: float = 0.5  # gradient norm clip
    val_every: int = 250  # steps between validations
    ckpt_every: int = 250  # steps between checkpoints
    val_fraction: float | None = None  # None: the folder's split; else re-split queries by this fraction
    val_max: int = 200  # validate on at most this many held-out triplets (evenly spread)
    augment: bool = True  # photometric augmentation of both images
    seed: int = 0
    workers: int = 0  # data loader processes
    resume: bool = False  # continue the run in `out` with its saved settings
    stop_at: int | None = None  # stop after this step (checkpointed); --resume continues
    amp: bool = True  # mixed precision (GPU only)
    progress: bool = True

    def check(self, new_run: bool = True) -> None:
        """Refuse bad settings; `new_run` False: a resumed run's saved ones, whose options that act on
        nothing were accepted when it started (refusing them now would strand the run)."""
        for name in ("steps", "batch", "val_every", "ckpt_every", "val_max"):
            if getattr(self, name) <= 0:
                raise UserError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be a positive integer")
        if not self.lr > 0 or not math.isfinite(self.lr):
            raise UserError(f"--lr {self.lr}: must be a positive number")
        if not self.geo_lr_scale > 0 or not math.isfinite(self.geo_lr_scale):
            raise UserError(f"--geo-lr-scale {self.geo_lr_scale}: must be a positive number")
        if not self.backbone_lr_scale > 0 or not math.isfinite(self.backbone_lr_scale):
            raise UserError(f"--backbone-lr-scale {self.backbone_lr_scale}: must be a positive number")
        if self.gate_lr is not None and not (self.gate_lr > 0 and math.isfinite(self.gate_lr)):
            raise UserError(f"--gate-lr {self.gate_lr}: must be a positive number")
        if not 0.0 <= self.map_image_dropout < 1.0:
            raise UserError(f"--map-image-dropout {self.map_image_dropout}: must lie in [0, 1)")
        if self.depth_input not in DEPTH_INPUTS:
            raise UserError(f"--depth-input {self.depth_input!r}: choose one of {', '.join(DEPTH_INPUTS)}")
        if self.depth_input != "product" and self.model != "geoloftr":
            raise UserError("--depth-input needs --model geoloftr: LoFTR sees no depth")
        if self.ungated_dropout and not self.map_image_dropout:
            raise UserError("--ungated-dropout acts on the windows --map-image-dropout blanks; give both")
        if self.map_image_dropout and self.model != "geoloftr":
            raise UserError("--map-image-dropout needs --model geoloftr: LoFTR has no depth to match through")
        if self.weight_decay < 0 or self.clip <= 0:
            raise UserError("--weight-decay must be >= 0 and --clip > 0")
        if self.warmup is not None and self.warmup < 0:
            raise UserError(f"--warmup {self.warmup}: must be >= 0 steps")
        if self.decay not in ("cosine", "step"):
            raise UserError(f"--decay {self.decay!r}: choose cosine or step")
        if self.val_fraction is not None and not 0 < self.val_fraction < 1:
            raise UserError(f"--val-fraction {self.val_fraction}: must lie in (0, 1)")
        if self.workers < 0:
            raise UserError(f"--workers {self.workers}: must be >= 0")
        if self.stop_at is not None and self.stop_at <= 0:
            raise UserError(f"--stop-at {self.stop_at}: must be a positive step")
        model_config = get_config(self.config)  # unknown names fail here, before anything is written
        if self.model not in ("geoloftr", "loftr"):
            raise UserError(f"--model {self.model!r}: choose geoloftr or loftr")
        if new_run:
            self._check_options_act(model_config)

    def _check_options_act(self, model_config) -> None:
        """Refuse options that would change nothing for this model and config: a run that silently
        ignores one is not the run its command line describes."""
        if self.model == "loftr":
            if model_config.depth_backbone != "resnet":
                # the config that differs only there is the one a LoFTR means (aliked-sunlit: aliked-tuned)
                twin = next((n for n, c in CONFIGS.items() if dataclasses.replace(c, name="") ==
                             dataclasses.replace(model_config, name="", depth_backbone="resnet")), None)
                raise UserError(f"--config {self.config} sets Geo-LoFTR's depth branch "
                                f"({model_config.depth_backbone}), which --model loftr lacks"
                                + (f"; use --config {twin}, the same model without it" if twin else ""))
            if self.geo_lr_scale != 1.0:
                raise UserError("--geo-lr-scale needs --model geoloftr: LoFTR has no depth branch or mergers")
            if self.gate_lr is not None:
                raise UserError("--gate-lr needs --model geoloftr: LoFTR has no merger gates")
        if self.gate_lr is not None and not model_config.merger_residual:
            raise UserError(f"--gate-lr: the mergers of --config {self.config} have no gates (they replace the map "
                            "features); gated configs: " + ", ".join(n for n, c in CONFIGS.items() if c.merger_residual))
        tuned = [n for n, c in CONFIGS.items() if c.backbone == "aliked" and c.backbone_train == "all"]
        if self.backbone_lr_scale != 1.0 and self.config not in tuned:
            raise UserError(f"--backbone-lr-scale acts on pretrained ALIKED blocks in training; --config {self.config} "
                            f"trains none: use one of {', '.join(tuned)}")


# Settings that only steer this invocation; everything else of a resumed run comes from its checkpoint.
RUNTIME_FIELDS = ("triplets", "out", "resume", "stop_at", "workers", "progress")


PRETRAINED_PREFIXES = ("backbone.block1.", "backbone.block2.", "backbone.block3.")  # ALIKED's blocks


def param_groups(model: torch.nn.Module, cfg: TrainConfig) -> list[dict]:
    """AdamW parameter groups: one, or with `geo_lr_scale` != 1 or a `gate_lr` the depth branch and
    mergers apart at that multiple of the rate, and their gates apart at `gate_lr` without weight decay;
    with `backbone_lr_scale` != 1 ALIKED's pretrained blocks apart at that multiple (last)."""
    named = list(model.named_parameters())
    pretrained = [p for n, p in named if n.startswith(PRETRAINED_PREFIXES)] if cfg.backbone_lr_scale != 1.0 else []
    tail = [{"params": pretrained, "lr": cfg.lr * cfg.backbone_lr_scale}] if pretrained else []
    named = [(n, p) for n, p in named if not (pretrained and n.startswith(PRETRAINED_PREFIXES))]
    geo = [p for n, p in named if n.startswith(GEO_PREFIXES) and not n.endswith(".gate")]
    if (cfg.geo_lr_scale == 1.0 and cfg.gate_lr is None) or not geo:
        return [{"params": [p for _, p in named]}] + tail
    gates = [p for n, p in named if n.startswith(GEO_PREFIXES) and n.endswith(".gate")]
    rest = [p for n, p in named if not n.startswith(GEO_PREFIXES)]
    scaled = cfg.lr * cfg.geo_lr_scale
    groups = [{"params": rest}, {"params": geo, "lr": scaled}]
    gate_lr = scaled if cfg.gate_lr is None else cfg.gate_lr
    return groups + ([{"params": gates, "lr": gate_lr, "weight_decay": 0.0}] if gates else []) + tail


def drop_map_images(batch: dict, fraction: float, ungated: bool = False) -> dict:
    """The batch with each map window's image blanked (zeros) with probability `fraction`, its depth
    kept; with `ungated`, `depth_only1` flags those windows for the mergers to pass ungated. Draws from
    torch's global RNG, which a resumed run restores."""
    if fraction <= 0:
        return batch
    image1 = batch["image1"]
    drop = torch.rand(image1.shape[0], device=image1.device) < fraction
    out = {**batch, "image1": torch.where(drop.view(-1, *[1] * (image1.dim() - 1)), torch.zeros_like(image1), image1)}
    if ungated:
        out["depth_only1"] = drop
    return out


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Learning-rate multiplier for optimizer step `step` (0-based): linear warm-up, then decay."""
    warmup = min(1875, cfg.steps // 20) if cfg.warmup is None else cfg.warmup
    if step < warmup:
        return (step + 1) / warmup
    t = (step - warmup) / max(1, cfg.steps - warmup)
    if cfg.decay == "cosine":
        return 0.5 * (1 + math.cos(math.pi * min(1.0, t)))
    return 0.5 ** sum(step >= m * cfg.steps for m in STEP_MILESTONES)
