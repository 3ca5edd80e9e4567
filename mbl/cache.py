"""Map-side feature cache: window features computed once per map, kept on disk and in memory.

A namespace (one folder) is keyed by the map file (path, size, mtime), the matcher's identity (name,
weights, settings), the resize and, for depth-aware matchers, the elevation file and z_top; inside it each
window's features are one `.npz` named by its box, so a new window layout reuses the windows it shares.
Files are written atomically: an interrupted run leaves no half entry.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np

from martian_cli.fileio import atomic_path, write_json

from .geometry import Elevation
from .matchers.base import Features, Matcher
from .search import Window


def _file_stamp(path: str | os.PathLike) -> dict:
    p = Path(path).resolve()
    st = p.stat()
    return {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


class FeatureCache:
    """Window features of one or more maps, on disk under `folder` (None: none) and in memory.

    The memory layer keeps the most recently used windows up to `memory_bytes`, so a process that
    localizes many queries against one map (the benchmark) reads each window from disk once.
    """

    def __init__(self, folder: str | os.PathLike | None = None, memory_bytes: int = 1 << 30):
        self.folder = Path(folder) if folder is not None else None
        self.memory_bytes = memory_bytes
        self._memory: OrderedDict[tuple[str, tuple[int, int, int, int]], Features] = OrderedDict()
        self._held = 0
        self.hits = 0
        self.misses = 0

    def namespace(self, map_path: str | os.PathLike, matcher: Matcher, resize_long_side: int,
                  elevation: Elevation | None = None) -> str:
        """The key of a map's features under one matcher and preprocessing (and elevation, for depth)."""
        key = {"map": _file_stamp(map_path), "matcher": matcher.identity(), "resize_long_side": resize_long_side}
        if matcher.uses_depth and elevation is not None:
            kind, _, path = elevation.source.partition(":")
            key["elevation"] = {"kind": kind, **_file_stamp(path), "z_top": elevation.z_top}
        ns = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
        if self.folder is not None and not (self.folder / ns / "key.json").exists():
            write_json(self.folder / ns / "key.json", key)  # what the folder holds, for people
        return ns

    def _path(self, ns: str, window: Window) -> Path:
        return self.folder / ns / f"{window.col0}_{window.row0}_{window.width}x{window.height}.npz"

    def get(self, ns: str, window: Window) -> Features | None:
        mem = self._memory.get((ns, window.box))
        if mem is not None:
            self._memory.move_to_end((ns, window.box))
            self.hits += 1
            return mem
        if self.folder is not None:
            p = self._path(ns, window)
            if p.exists():
                with np.load(p, allow_pickle=False) as z:
                    feats = {k: z[k] for k in z.files}
                self._remember(ns, window, feats)
                self.hits += 1
                return feats
        self.misses += 1
        return None

    def _remember(self, ns: str, window: Window, feats: Features) -> None:
        key = (ns, window.box)
        if key in self._memory:
            return
        self._memory[key] = feats
        self._held += sum(v.nbytes for v in feats.values())
        while self._held > self.memory_bytes and self._memory:
            _, old = self._memory.popitem(last=False)
            self._held -= sum(v.nbytes for v in old.values())

    def put(self, ns: str, window: Window, feats: Features) -> None:
        self._remember(ns, window, feats)
        if self.folder is not None:
            with atomic_path(self._path(ns, window)) as tmp:
                np.savez(tmp, **feats)
