"""Does a depth input hold what the query shows? Frozen ALIKED features, before any training.

For held-out triplets, each query cell (ALIKED's block3, 1/8) looks for its nearest neighbour (cosine) in the
block3 features of four map-side inputs: the map window as given (relit, for a relit folder), the window's
DTM shaded by the query's sun (`geoloftr.backbone.sunlit_relief`, what config `aliked-sunlit` feeds its
depth branch), the same lit from the opposite azimuth, and the three fixed lights of `aliked-relief`
(`shaded_relief`). A hit is a neighbour within one cell of where the renderer's geometry puts the query
cell. An input whose hit rate stays at chance gives a depth branch nothing a query can be matched to; one
well above it is a start that training can build on. Binned by map sun elevation.

    .venv/bin/python -m mbl.bench.relief_signal --triplets FOLDER [--split val] [--max-pairs 48] [--out F.json]
"""

from __future__ import annotations

from pathlib import Path

from martian_cli.errors import UserError
from martian_cli.fileio import write_json

from .triplet_study import run_study, study_parser

LOW_MAP_SUN_DEG = 5.0  # the bins: map sun at or below this elevation, and above


def _inputs(sample: dict):
    """Map-side inputs of one triplet, [1, C, H, W] each, in 0..1."""
    import torch

    from geoloftr.backbone import shaded_relief, sunlit_relief

    depth, sun = sample["depth1"][None], sample["sun0"][None]
    return {"map window": sample["image1"][None],
            "DTM lit by the query's sun": sunlit_relief(depth, sun),
            "DTM lit from the opposite azimuth": sunlit_relief(depth, sun + torch.tensor([[0.0, 180.0]])),
            "DTM lit by three fixed lights": shaded_relief(depth)}


def relief_signal(triplets: Path, split: str = "val", max_pairs: int = 48) -> dict:
    import numpy as np
    import torch
    import torch.nn.functional as F

    from geoloftr.backbone import AlikedBackbone
    from geoloftr.config import get_config
    from geoloftr.train import spread
    from geoloftr.triplet_dataset import TripletDataset
    from geoloftr.warp import warp_query_to_window

    ds = TripletDataset(triplets, split=split)
    idx = spread(list(range(len(ds))), max_pairs)
    blocks = AlikedBackbone(get_config("aliked")).eval()
    counts: dict[str, dict[str, list[int]]] = {}
    chance = []
    with torch.no_grad():
        for i in idx:
            s = ds[i]
            q = F.normalize(blocks.blocks(s["image0"][None])[1][0], dim=0)
            h, w = q.shape[1:]
            ys, xs = np.mgrid[0:h, 0:w]
            uv0 = torch.tensor(np.stack([xs.ravel(), ys.ravel()], 1) * 8.0, dtype=torch.float32)
            uv1, valid = warp_query_to_window({k: v for k, v in s.items() if torch.is_tensor(v)}, uv0)
            cell = (uv1 / 8.0).round().long()
            ok = valid & (cell[:, 0] >= 0) & (cell[:, 0] < w) & (cell[:, 1] >= 0) & (cell[:, 1] < h)
            if not ok.any():
                continue
            chance.append(9.0 / (h * w))
            bin_ = "map EL <= 5" if ds.entries[i]["map_sun"][0] <= LOW_MAP_SUN_DEG else "map EL > 5"
            for name, x in _inputs(s).items():
                m = F.normalize(blocks.blocks(x)[1][0], dim=0).flatten(1)
                best = (q.flatten(1)[:, ok].T @ m).argmax(1)
                hit = ((best % w - cell[ok, 0]).abs() <= 1) & ((best // w - cell[ok, 1]).abs() <= 1)
                for key in ("all", bin_):
                    c = counts.setdefault(name, {}).setdefault(key, [0, 0])
                    c[0] += int(hit.sum())
                    c[1] += int(ok.sum())
    if not chance:
        raise UserError(f"{triplets}: no {split} triplet has a query cell inside its window")
    return {"triplets": str(triplets), "split": split, "pairs": len(idx), "chance": float(np.mean(chance)),
            "hit_rate": {name: {k: h / max(n, 1) for k, (h, n) in bins.items()} for name, bins in counts.items()},
            "cells": {name: {k: n for k, (_, n) in bins.items()} for name, bins in counts.items()}}


def main() -> None:
    args = study_parser(__doc__).parse_args()
    result = run_study(relief_signal, args.triplets, args.split, args.max_pairs)
    print(f"nearest neighbour within one cell ({result['pairs']} pairs; chance {100 * result['chance']:.1f}%):")
    for name, bins in result["hit_rate"].items():
        print(f"  {name}: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in sorted(bins.items())))
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    main()
