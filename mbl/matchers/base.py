"""The matcher interface every matcher implements, and image helpers they share.

A matcher splits into three steps so the localizer can run the query side once per query and cache the
map side per window: `encode_query`, `encode_window` (or the batched `encode_windows`) and
`match_features` (or the batched `match_windows`). Features are dicts of numpy arrays, so the cache can store them without pickle.
`match` chains the three for a single pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoloftr.preprocess import to_uint8

Features = dict[str, np.ndarray]


@dataclass
class Matches:
    """Correspondences between a query image and a map window, in their pixel coordinates."""

    kpts_query: np.ndarray  # (N, 2) float (x, y)
    kpts_window: np.ndarray  # (N, 2) float (x, y)
    conf: np.ndarray  # (N,) in [0, 1], higher is better

    @classmethod
    def empty(cls) -> "Matches":
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))

    def __len__(self) -> int:
        return len(self.conf)

    def top(self, k: int) -> "Matches":
        """The k most confident matches."""
        if len(self) <= k:
            return self
        idx = np.argsort(-self.conf, kind="stable")[:k]
        return Matches(self.kpts_query[idx], self.kpts_window[idx], self.conf[idx])


class Matcher:
    """Base class: subclasses set `name` and implement the three steps."""

    name: str = ""
    uses_depth: bool = False  # True when window features depend on the window's depth
    depth_input: str = "product"  # the depth it was trained on (geoloftr.triplet_dataset.DEPTH_INPUTS)
    needs_sun: bool = False  # True when window features depend on the query's sun too (`set_query_sun`)
    weights: str | None = None  # what the output reports as the weights used
    # How many of its matches localization keeps (LocalizeConfig leaves them to the matcher): the best
    # `top_k_per_window` of each window, then a global confidence threshold lowered until `min_matches`
    # remain. The paper's 500 and 100 suit matchers whose confidence singles out the right matches.
    top_k_per_window: int = 500
    min_matches: int = 100

    def identity(self) -> str:
        """Everything the window features depend on besides the window itself (for the cache key)."""
        return self.name

    def encode_query(self, image: np.ndarray) -> Features:
        raise NotImplementedError

    def encode_window(self, image: np.ndarray, depth_norm: np.ndarray | None = None) -> Features:
        raise NotImplementedError

    def encode_windows(self, images: list[np.ndarray], depths: list[np.ndarray | None]) -> list[Features]:
        """Batched map side; the default encodes one window at a time."""
        return [self.encode_window(im, d) for im, d in zip(images, depths, strict=True)]

    def match_features(self, query: Features, window: Features) -> Matches:
        raise NotImplementedError

    def match_windows(self, query: Features, windows: list[Features]) -> list[Matches]:
        """Batched joint stage; the default matches one window at a time."""
        return [self.match_features(query, w) for w in windows]

    def match(self, query_img: np.ndarray, window_img: np.ndarray,
              window_depth_norm: np.ndarray | None = None) -> Matches:
        """Match one query image against one map window (uint8 or float grayscale images)."""
        return self.match_features(self.encode_query(to_uint8(query_img)),
                                   self.encode_window(to_uint8(window_img), window_depth_norm))


def image_tensor(image: np.ndarray, device="cpu"):
    """uint8 (H, W) -> float tensor (1, 1, H, W) in [0, 1]."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32) / 255.0)[None, None].to(device)


def torch_device():
    import torch

    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
