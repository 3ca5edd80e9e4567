"""LoFTR and Geo-LoFTR (geoloftr.model) behind the matcher interface, split for localization.

The query backbone runs once per query (`encode_query`); the map side (backbone, and for Geo-LoFTR the
depth backbone and the mergers) runs once per window, batched (`encode_windows`), and is what the
feature cache stores; only the joint stage (coarse transformer, matching, fine stage) runs per
(query, window), batched over windows (`match_windows`).
"""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError

from .base import Features, Matcher, Matches, image_tensor, torch_device

STRIDE = 8  # image sides must be multiples of the coarse stride


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@functools.cache
def _model_and_input(path: Path, mtime_ns: int) -> tuple[str, str]:
    """(model kind, map input) of a checkpoint, read once per file version (a read is a full torch.load)."""
    from geoloftr.checkpoints import checkpoint_map_input, read_checkpoint

    ckpt = read_checkpoint(path)
    return ckpt["model"], checkpoint_map_input(ckpt)


def shipped_checkpoint(kind: str, relit: bool = False) -> Path | None:
    """The shipped checkpoint (geoloftr/weights/*.pt) holding a `kind` model, if any: with `relit`, the one
    trained on relit map windows when one ships (what `--relight` feeds it), else the plain one."""
    from . import shipped_weights

    found = {}
    for path in shipped_weights():
        model, map_input = _model_and_input(path, path.stat().st_mtime_ns)
        if model == kind:
            found.setdefault(map_input, path)
    return found.get("relit" if relit else "plain") or found.get("plain")


def load_matcher_model(kind: str, path: Path):
    """Our checkpoint (with its own config), or a public LoFTR / Geo-LoFTR release (the `full` config); and
    the depth input its weights were trained on (`train --depth-input`; public releases: the product's)."""
    import torch

    from geoloftr.checkpoints import FORMAT, checkpoint_depth_input, load_weights, model_of, state_dict_from_file
    from geoloftr.config import get_config
    from geoloftr.model import build_model

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # not ours: state_dict_from_file below says what is wrong with the file
        ckpt = None
    if isinstance(ckpt, dict) and ckpt.get("format") == FORMAT:
        return model_of(ckpt, path, kind), checkpoint_depth_input(ckpt)
    model = build_model(kind, get_config("full"), pretrained=False)
    load_weights(model, state_dict_from_file(path), allow_loftr_init=False)
    return model.eval(), "product"


class LoftrMatcher(Matcher):
    """`kind` "loftr" or "geoloftr"; `weights` a checkpoint path (default: the shipped one, for `relit` map
    windows the one trained on them)."""

    # Our CPU-trained weights spread their dual-softmax confidence thinly: the paper's 100 matches left
    # RANSAC 10-25 inliers and poses 1-4 m off, where 1000 of the up to 2000 a window gives place them
    # within 1 m (docs/results.md, "Match selection for the learned matchers")
    top_k_per_window = 2000
    min_matches = 1000

    def __init__(self, kind: str, weights: str | os.PathLike | None = None, device=None, relit: bool = False):
        import torch

        self.name = kind
        self.uses_depth = kind == "geoloftr"
        path = Path(weights) if weights is not None else shipped_checkpoint(kind, relit)
        if path is None:
            raise UserError(f"no shipped {kind} weights (geoloftr/weights/*.pt); pass --weights CHECKPOINT "
                            "or use --matcher sift")
        self.device = device or torch_device()
        model, self.depth_input = load_matcher_model(kind, path)
        self.model = model.to(self.device)
        self.weights = str(path)
        self._sha = _sha256(path)
        self._torch = torch
        self._query_memo = None
        # a Geo-LoFTR whose depth branch shades the DTM by the query's sun (config `aliked-sunlit`)
        self.needs_sun = self.uses_depth and self.model.config.needs_sun
        self.query_sun: tuple[float, float] | None = None

    def set_query_sun(self, sun) -> None:
        """The query's sun (elevation, compass azimuth, degrees) for the windows encoded from now on; only
        a sun-lit depth branch uses it, and it then names the window features (`identity`)."""
        self.query_sun = None if sun is None else (float(sun[0]), float(sun[1]))

    def identity(self) -> str:
        import kornia

        # the window features depend on the libraries too (as SIFT's on OpenCV's)
        sun = f":sun{self.query_sun[0]:g},{self.query_sun[1]:g}" if self.needs_sun and self.query_sun else ""
        return (f"{self.name}:{self._sha}:{self.model.config.name}"
                f":torch{self._torch.__version__}:kornia{kornia.__version__}{sun}")

    # -- tensors <-> cacheable features
    def _pad(self, images: list[np.ndarray], extra: list[np.ndarray] | None = None):
        """Stack images (same size) padded to multiples of 8, with the validity mask when padded."""
        torch = self._torch
        h, w = images[0].shape
        H, W = -(-h // STRIDE) * STRIDE, -(-w // STRIDE) * STRIDE
        x = torch.zeros(len(images), 1, H, W, device=self.device)
        for i, im in enumerate(images):
            x[i, :, :h, :w] = image_tensor(im, self.device)[0]
        d = None
        if extra is not None:
            d = torch.zeros(len(images), 1, H, W, device=self.device)
            for i, e in enumerate(extra):
                d[i, 0, :h, :w] = torch.as_tensor(e, device=self.device)
        mask = None
        if (H, W) != (h, w):
            mask = torch.zeros(len(images), H, W, dtype=torch.bool, device=self.device)
            mask[:, :h, :w] = True
        return x, d, mask

    @staticmethod
    def _to_numpy(feats: dict, i: int) -> Features:
        return {k: v[i].detach().cpu().numpy() for k, v in feats.items()}

    def _to_torch(self, feats: list[Features]) -> dict:
        torch = self._torch
        return {k: torch.stack([torch.as_tensor(f[k]) for f in feats]).to(self.device) for k in feats[0]}

    # -- the matcher interface
    def encode_query(self, image: np.ndarray) -> Features:
        x, _, mask = self._pad([image])
        with self._torch.inference_mode():
            return self._to_numpy(self.model.encode_query(x, mask), 0)

    def encode_window(self, image: np.ndarray, depth_norm: np.ndarray | None = None) -> Features:
        return self.encode_windows([image], [depth_norm])[0]

    def encode_windows(self, images: list[np.ndarray], depths: list[np.ndarray | None]) -> list[Features]:
        if self.uses_depth and any(d is None for d in depths):
            raise UserError("geoloftr needs each map window's depth; give the map's elevation (--dtm or _depth.tif)")
        sun = None  # without one, a depth branch lit by it refuses (geoloftr.backbone.ReliefBackbone)
        if self.needs_sun and self.query_sun is not None:
            sun = self._torch.tensor([self.query_sun] * len(images), dtype=self._torch.float32, device=self.device)
        x, d, mask = self._pad(images, depths if self.uses_depth else None)
        with self._torch.inference_mode():
            feats = self.model.encode_map(x, d, mask, sun=sun)
        return [self._to_numpy(feats, i) for i in range(len(images))]

    def match_features(self, query: Features, window: Features) -> Matches:
        return self.match_windows(query, [window])[0]

    def match_windows(self, query: Features, windows: list[Features]) -> list[Matches]:
        """The joint stage for one query against several windows at once."""
        torch = self._torch
        if self._query_memo is None or self._query_memo[0] is not query:  # one upload per query, not per batch
            self._query_memo = (query, self._to_torch([query]))
        with torch.inference_mode():
            out = self.model.match(self._query_memo[1], self._to_torch(windows))
        b = out["b_ids"].cpu().numpy()
        k0 = out["mkpts0"].float().cpu().numpy().astype(np.float64)
        k1 = out["mkpts1"].float().cpu().numpy().astype(np.float64)
        conf = out["mconf"].float().cpu().numpy().astype(np.float64)
        return [Matches(k0[b == i], k1[b == i], conf[b == i]) for i in range(len(windows))]
