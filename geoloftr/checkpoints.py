"""Checkpoints: the public LoFTR / Geo-LoFTR releases, and our own files. All read with weights_only=True.

- Public LoFTR (e.g. outdoor_ds.ckpt): a PyTorch Lightning file, weights under 'state_dict' with a
  'matcher.' prefix. Loads strictly into `LoFTR(get_config("full"))`, and into `GeoLoFTR` for all
  but the depth branch and the mergers (they keep their initialisation: how the paper started).
- Public Geo-LoFTR release: weights under ['model']['models']['matcher'].
- Ours: {'format', 'model' ('loftr'|'geoloftr'), 'config_name', 'config' (all fields), 'state_dict',
  'extra' (anything weights_only can load: numbers, strings, lists, dicts, tensors)}, written atomically.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import torch
from torch import Tensor

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path

from .config import ModelConfig
from .model import LoFTR, build_model

FORMAT = "mars-mbl/geoloftr-checkpoint/1"
# what a LoFTR state dict lacks that a Geo-LoFTR one has
GEO_PREFIXES = ("backbone_depth.", "geo_merger_coarse.", "geo_merger_fine.")


def _torch_load(path: str | os.PathLike):
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # the weights-only unpickler raises whatever the bytes provoke: KeyError, OSError...
        raise UserError(f"{path} is not a checkpoint torch can load safely (weights_only): "
                        f"{_why_unloadable(path, exc)}") from None


def _why_unloadable(path: Path, exc: Exception) -> str:
    """Why torch could not load `path`, in our words: torch's own text advises loading with
    weights_only=False, which would run whatever code the file holds."""
    found = re.search(r"GLOBAL (\S+) was not an allowed global", str(exc))
    if found:
        return f"it holds {found[1]}, a class a weights-only load refuses (unpickling it could run code)"
    if path.stat().st_size == 0:
        return "the file is empty"
    return "the file is cut short, damaged or not a PyTorch file"


def load_public_loftr(path: str | os.PathLike) -> dict[str, Tensor]:
    """State dict of a public LoFTR Lightning checkpoint, 'matcher.' prefix removed."""
    return _loftr_state(_torch_load(path), path)


def _loftr_state(ckpt, path) -> dict[str, Tensor]:
    sd = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    if not isinstance(sd, dict):
        raise UserError(f"{path} is not a LoFTR Lightning checkpoint: it has no 'state_dict'")
    out = {k.removeprefix("matcher."): v for k, v in sd.items() if k.startswith("matcher.")}
    if not out:
        raise UserError(f"{path}: its state_dict has no 'matcher.' weights; it is not a LoFTR checkpoint")
    return out


def load_public_geoloftr(path: str | os.PathLike) -> dict[str, Tensor]:
    """State dict of the public Geo-LoFTR release (under ['model']['models']['matcher'])."""
    return _geoloftr_state(_torch_load(path), path)


def _geoloftr_state(ckpt, path) -> dict[str, Tensor]:
    try:
        sd = ckpt["model"]["models"]["matcher"]
    except (KeyError, TypeError):
        raise UserError(f"{path} is not a Geo-LoFTR release: it has no ['model']['models']['matcher']") from None
    if not isinstance(sd, dict):
        raise UserError(f"{path}: ['model']['models']['matcher'] is not a state dict")
    return sd


def _some(keys, n: int = 3) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:n]) + (f" and {len(keys) - n} more" if len(keys) > n else "")


def load_weights(model: LoFTR, state_dict: dict[str, Tensor], allow_loftr_init: bool = True) -> list[str]:
    """Load `state_dict` into `model`, strictly; returns the keys left at their initialisation.

    With `allow_loftr_init`, a GeoLoFTR takes a plain LoFTR state dict: its depth branch and mergers
    (all of them, or none) stay as they are. Any other missing, unexpected or misshapen key is a
    UserError naming the keys.
    """
    own = model.state_dict()
    missing = set(own) - set(state_dict)
    unexpected = set(state_dict) - set(own)
    geo = {k for k in own if k.startswith(GEO_PREFIXES)}
    left = geo if allow_loftr_init and geo and missing == geo else set()
    problems = []
    if unexpected:
        problems.append(f"{len(unexpected)} keys the {type(model).__name__} lacks ({_some(unexpected)})")
    if missing - left:
        problems.append(f"{len(missing - left)} keys missing ({_some(missing - left)})")
    shapes = [
        f"{k} {tuple(state_dict[k].shape)} vs {tuple(own[k].shape)}"
        for k in sorted(set(own) & set(state_dict))
        if tuple(state_dict[k].shape) != tuple(own[k].shape)
    ]
    if shapes:
        more = f" and {len(shapes) - 2} more" if len(shapes) > 2 else ""
        problems.append(f"{len(shapes)} shapes differ, checkpoint vs model: {'; '.join(shapes[:2])}{more}")
    if problems:
        raise UserError(
            f"checkpoint does not fit {type(model).__name__}({model.config.name}): {'; '.join(problems)}; "
            "check --model and --config"
        )
    model.load_state_dict(state_dict, strict=False)
    return sorted(left)


def save_checkpoint(path: str | os.PathLike, model: LoFTR, config_name: str, extra: dict | None = None) -> None:
    """Write our checkpoint (module docstring) atomically: a crash never leaves a half file."""
    payload = {
        "format": FORMAT,
        "model": model.kind,
        "config_name": config_name,
        "config": model.config.as_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": extra or {},
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def map_input_of(triplets_meta: dict) -> str:
    """The map input of a triplets folder (its manifest's meta): relit when made with --relight."""
    return "relit" if (triplets_meta.get("relight") or {}).get("enabled") else "plain"


def checkpoint_map_input(ckpt: dict) -> str:
    """The map input our checkpoint was trained on (files from before the marker: plain)."""
    return (ckpt.get("extra") or {}).get("map_input", "plain")


def checkpoint_depth_input(ckpt: dict) -> str:
    """The depth I_C our checkpoint was trained on (`train --depth-input`; files without it: product)."""
    return (ckpt.get("extra") or {}).get("depth_input", "product")


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Our checkpoint as a dict (for 'extra', e.g. optimizer state when resuming)."""
    ckpt = _torch_load(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise UserError(f"{path} is not a mars-mbl model checkpoint (public releases: load_public_loftr/geoloftr)")
    return ckpt


def load_model(path: str | os.PathLike, kind: str | None = None) -> LoFTR:
    """Rebuild the model of our checkpoint, in eval mode; `kind` ('loftr'|'geoloftr') must match if given."""
    return model_of(read_checkpoint(path), path, kind)


def model_of(ckpt: dict, path: str | os.PathLike, kind: str | None = None) -> LoFTR:
    """`load_model` of a checkpoint already read (`read_checkpoint`; `path` names it in errors)."""
    if kind is not None and ckpt["model"] != kind:
        raise UserError(f"{path} holds a {ckpt['model']} model, not {kind}")
    model = build_model(ckpt["model"], ModelConfig.from_dict(ckpt["config"]), pretrained=False)
    load_weights(model, ckpt["state_dict"], allow_loftr_init=False)
    return model.eval()


def state_dict_from_file(path: str | os.PathLike) -> dict[str, Tensor]:
    """Weights of any of the three layouts: ours, a public LoFTR or a public Geo-LoFTR file."""
    ckpt = _torch_load(path)
    if isinstance(ckpt, dict) and ckpt.get("format") == FORMAT:
        return ckpt["state_dict"]
    if isinstance(ckpt, dict) and "state_dict" in ckpt:
        return _loftr_state(ckpt, path)
    if isinstance(ckpt, dict) and "model" in ckpt:
        return _geoloftr_state(ckpt, path)
    raise UserError(f"{path}: not a LoFTR, Geo-LoFTR or mars-mbl checkpoint")
