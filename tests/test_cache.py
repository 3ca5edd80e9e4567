"""The feature cache's keys: a map's content (not its path, size and mtime) and the matcher's identity."""

from __future__ import annotations

import os
import shutil

import numpy as np

from martian_cli.frames import Grid
from martian_cli.geotiff import write_geotiff
from mbl import cache as cache_module
from mbl.cache import FeatureCache, content_stamp
from mbl.matchers import make_matcher
from mbl.search import Window


def _replace_keeping_stat(path, data: bytes) -> None:
    """What `cp -p` / `rsync -a` do to a file: other bytes, same size, same mtime."""
    st = os.stat(path)
    assert len(data) == st.st_size
    with open(path, "r+b") as f:
        f.write(data)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert os.stat(path).st_size == st.st_size and os.stat(path).st_mtime_ns == st.st_mtime_ns


def test_same_size_same_mtime_replacement_is_another_namespace(tmp_path):
    grid = Grid(0.0, 0.0, 0.25, 64, 64)
    a = write_geotiff(tmp_path / "m.tif", np.zeros((64, 64), np.uint8), grid)
    write_geotiff(tmp_path / "other.tif", np.full((64, 64), 7, np.uint8), grid)
    sift = make_matcher("sift")
    cache = FeatureCache(tmp_path / "c")
    ns = cache.namespace(a, sift, 640)
    w = Window(0, 0, 32, 24)
    cache.put(ns, w, {"kpts": np.zeros((1, 2), np.float32), "desc": np.zeros((1, 128), np.float32)})
    _replace_keeping_stat(a, (tmp_path / "other.tif").read_bytes())
    fresh = FeatureCache(tmp_path / "c")
    assert fresh.namespace(a, sift, 640) != ns  # stale features are not served
    assert fresh.get(fresh.namespace(a, sift, 640), w) is None


def test_namespace_follows_content_not_path_or_times(tmp_path):
    grid = Grid(0.0, 0.0, 0.25, 64, 64)
    a = write_geotiff(tmp_path / "m.tif", np.zeros((64, 64), np.uint8), grid)
    sift = make_matcher("sift")
    cache = FeatureCache(tmp_path / "c")
    ns = cache.namespace(a, sift, 640)
    st = os.stat(a)
    os.utime(a, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # touched, same bytes
    assert cache.namespace(a, sift, 640) == ns
    b = shutil.copy(a, tmp_path / "copy.tif")  # the same map elsewhere
    assert cache.namespace(b, sift, 640) == ns
    assert (tmp_path / "c" / ns / "key.json").exists()


def test_large_files_are_keyed_by_a_sample_that_follows_changes(tmp_path, monkeypatch):
    monkeypatch.setattr(cache_module, "FULL_HASH_BYTES", 1 << 16)
    monkeypatch.setattr(cache_module, "HEAD_BYTES", 1 << 10)
    monkeypatch.setattr(cache_module, "SAMPLE_BLOCKS", 8)
    monkeypatch.setattr(cache_module, "SAMPLE_BLOCK_BYTES", 256)
    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()
    p = tmp_path / "big.tif"
    p.write_bytes(data)
    first = content_stamp(p)
    assert first["hash"].startswith("sha256-sampled") and first["size"] == len(data)
    for offset in (0, len(data) - 1, (len(data) - 256) * 3 // 7):  # head, tail, a sampled block
        changed = bytearray(data)
        changed[offset] ^= 0xFF
        _replace_keeping_stat(p, bytes(changed))
        assert content_stamp(p) != first, offset
    _replace_keeping_stat(p, data)
    assert content_stamp(p) == first
    p.write_bytes(data + b"x")  # another size
    assert content_stamp(p) != first

