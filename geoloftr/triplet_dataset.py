"""Reading a triplets folder (`geoloftr.triplets` writes it): `TripletDataset`, the triplets as tensors
for training, and `inspect_triplet`, a picture of one with its ground-truth correspondences drawn."""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import torch

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path, check_writable, read_json

from . import warp
from .preprocess import normalize_depth
from .triplets import FORMAT, QUERY_ARRAYS, WINDOW_ARRAYS, not_triplets

# I_C of a stored window: the product DTM's depth (what a flight has), or the renderer's true surface
# (an oracle, `train --depth-input truth`: what a DTM that resolved every rock would give; never for flight)
DEPTH_INPUTS = ("product", "truth")


def depth_input_of(arrays: dict[str, np.ndarray], depth_input: str = "product") -> np.ndarray:
    """I_C of a stored triplet's window as float32, DTM holes as 0, normalised as `depth1` is."""
    if depth_input == "truth":
        return normalize_depth(arrays["truth_depth1"])
    if depth_input != "product":
        raise UserError(f"depth input {depth_input!r}: choose one of {', '.join(DEPTH_INPUTS)}")
    return np.nan_to_num(arrays["depth1"].astype(np.float32), nan=0.0)


class TripletDataset(torch.utils.data.Dataset):
    """Triplets of a folder as dicts of tensors, for training.

    image0, image1: (1, H, W) float32 in [0, 1]; depth1: (1, H, W) float32 I_C with DTM holes as 0;
    the ground-truth geometry of `geoloftr.warp` (depth0, K0, R_world_from_cam0, center0,
    truth_depth1, res1) as float32 tensors; sun0: (2,) the query's sun (elevation, compass azimuth, deg);
    `index`: the triplet's index in the folder.
    split: 'train', 'val' (held-out queries) or 'all'; depth_input: see `depth_input_of`.
    """

    def __init__(self, folder: str | Path, split: str = "train", depth_input: str = "product"):
        self.folder = Path(folder)
        self.depth_input = depth_input
        if split not in ("train", "val", "all"):
            raise UserError(f"split {split!r}: expected train, val or all")
        if depth_input not in DEPTH_INPUTS:
            raise UserError(f"depth input {depth_input!r}: choose one of {', '.join(DEPTH_INPUTS)}")
        path = self.folder / "manifest.json"
        if not path.exists():
            raise UserError(f"{self.folder}: no manifest.json; make triplets with `mars-mbl make-triplets`")
        try:
            manifest = read_json(path)
        except (ValueError, UnicodeDecodeError) as exc:  # make-triplets rebuilds it from manifest.d/
            raise UserError(f"{path}: not valid JSON ({exc}); rerun `mars-mbl make-triplets` with the same options "
                            "to rebuild it") from None
        self.meta = manifest.get("meta", {})
        if self.meta.get("format") != FORMAT:
            raise UserError(f"{self.folder}: {not_triplets(self.meta)}; make triplets from it first: mars-mbl "
                            f"make-triplets --renders {self.folder} --out TRIPLETS")
        self.entries: list[dict] = []  # index, file, slot in file, manifest entry
        i = 0
        for key in sorted(manifest.get("items", {})):
            item = manifest["items"][key]
            for t, entry in enumerate(item["triplets"]):
                if split == "all" or entry["split"] == split:
                    self.entries.append({"index": i, "file": item["file"], "slot": t, **entry})
                i += 1
        if not self.entries:
            which = {"train": "training", "val": "held-out", "all": ""}[split]
            hint = "make some with mars-mbl make-triplets" if split == "all" else "make more, or change --val-fraction"
            raise UserError(f"{self.folder}: holds no {which + ' ' if which else ''}triplets; {hint}")
        # refused up front, not at the first batch: every item carries sun0 (the query's sun), whatever the model
        if any(e.get("query_sun") is None or e.get("map_sun") is None for e in self.entries):
            raise UserError(f"{self.folder}: its triplets carry no suns (query_sun, map_sun): made before triplets "
                            "recorded them; make them again with this version (mars-mbl make-triplets, a new --out)")

    def __len__(self) -> int:
        return len(self.entries)

    def arrays(self, i: int) -> dict[str, np.ndarray]:
        e = self.entries[i]
        path = self.folder / e["file"]
        try:
            with np.load(path, allow_pickle=False) as z:
                return ({n: z[f"query/{e['query']}/{n}"] for n in QUERY_ARRAYS}
                        | {n: z[f"t{e['slot']:03d}/{n}"] for n in WINDOW_ARRAYS})
        except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error) as err:
            if isinstance(err, FileNotFoundError):
                raise UserError(f"{path}: triplet part missing; rerun `mars-mbl make-triplets` with the same "
                                "options to make it again") from None
            kind = type(err).__name__ if type(err).__module__ == "builtins" else \
                f"{type(err).__module__}.{type(err).__name__}"
            raise UserError(f"{path}: triplet part truncated or damaged ({kind}); delete it and rerun "
                            "`mars-mbl make-triplets` with the same options to make it again") from None

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        a = self.arrays(i)
        out = {
            "image0": torch.from_numpy(a["image0"].astype(np.float32) / 255.0)[None],
            "image1": torch.from_numpy(a["image1"].astype(np.float32) / 255.0)[None],
            "depth1": torch.from_numpy(depth_input_of(a, self.depth_input))[None],
        }
        for n in warp.GEOMETRY_KEYS:
            out[n] = torch.from_numpy(np.asarray(a[n], dtype=np.float32))
        out["sun0"] = torch.tensor(self.entries[i]["query_sun"], dtype=torch.float32)
        out["index"] = torch.tensor(self.entries[i]["index"])
        return out


def inspect_triplet(folder: str | Path, index: int, out_png: str | Path, n_lines: int = 40) -> dict:
    """Picture of one triplet: query | window | depth, with ground-truth correspondences drawn."""
    check_writable(out_png, "--out")
    ds = TripletDataset(folder, split="all")
    if not 0 <= index < len(ds):
        raise UserError(f"--index {index}: the folder holds triplets 0..{len(ds) - 1}")
    a = ds.arrays(index)
    entry = ds.entries[index]
    h, w = a["image0"].shape
    step = 8
    vv, uu = np.mgrid[step // 2:h:step, step // 2:w:step]
    uv0 = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    uv1, valid = warp.warp_query_to_window(a, uv0)
    uv1, valid = uv1.numpy(), valid.numpy()
    rng = np.random.default_rng(index)
    picks = rng.permutation(np.flatnonzero(valid))[:n_lines]
    depth = np.nan_to_num(a["depth1"].astype(np.float32), nan=0.0)
    lo = float(depth[depth > 0].min()) if (depth > 0).any() else 0.0
    depth_u8 = np.clip((depth - lo) / max(1e-6, 1 - lo) * 255, 0, 255).astype(np.uint8)
    zoom = max(1, 480 // w)  # small triplets are drawn larger so the lines can be followed
    panels = [cv2.cvtColor(a["image0"], cv2.COLOR_GRAY2BGR), cv2.cvtColor(a["image1"], cv2.COLOR_GRAY2BGR),
              cv2.applyColorMap(depth_u8, cv2.COLORMAP_VIRIDIS)]
    canvas = cv2.resize(np.concatenate(panels, axis=1), (3 * w * zoom, h * zoom), interpolation=cv2.INTER_NEAREST)

    def px(uv, panel):  # pixel-centre coordinates -> canvas point
        return (int(round((uv[0] + 0.5 + panel * w) * zoom - 0.5)), int(round((uv[1] + 0.5) * zoom - 0.5)))

    hues = cv2.applyColorMap(np.arange(0, 256, dtype=np.uint8)[:, None], cv2.COLORMAP_HSV)[:, 0]
    for n, k in enumerate(picks):
        col = tuple(int(x) for x in hues[n * 255 // max(1, len(picks))])
        p0, p1, p2 = px(uv0[k], 0), px(uv1[k], 1), px(uv1[k], 2)
        cv2.line(canvas, p0, p1, col, 1, cv2.LINE_AA)
        for p in (p0, p1, p2):
            cv2.circle(canvas, p, 3, col, 1, cv2.LINE_AA)
    label = (f"#{index} {entry['query']} | {entry['map']} | sun offset el {entry['sun_offset']['el']:+.0f} "
             f"az {entry['sun_offset']['az']:+.0f} | overlap {entry['overlap']:.2f} | window {entry['window']}")
    header = np.zeros((22, canvas.shape[1], 3), np.uint8)
    cv2.putText(header, label, (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    canvas = np.concatenate([header, canvas], axis=0)
    ok, png = cv2.imencode(".png", canvas)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    with atomic_path(out_png) as tmp:
        tmp.write_bytes(png.tobytes())
    return {"out": str(out_png), "index": index, "matches_drawn": int(len(picks)),
            "valid_fraction": float(valid.mean()), **{k: entry[k] for k in ("query", "map", "overlap")}}
