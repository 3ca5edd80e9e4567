"""Does a Geo-LoFTR checkpoint use its depth input? Held-out triplets matched four ways.

Each pair is matched with its own map depth, with the depth of another window of the split (same size,
other terrain) and with a flat DTM's (normalised depth 1 everywhere), for a depth branch shaded by the
query's sun (`aliked-sunlit`) with that sun moved to the opposite azimuth, and by its depth alone (the map
image blanked, the mergers passing their output ungated, as `train --ungated-dropout` trains it: what
the depth branch has learned by itself); the renderer's geometry judges the matches, as `bench sun-val`
does. A model that takes its geometry from the depth loses precision when the depth lies; one whose
mergers learned to ignore it does not. Beside it, per merger: the share of the map features the merger
adds (|merged - image features| / |image features|) and how much another window's depth changes the
merged features (relative), on the same windows.

    .venv/bin/python -m mbl.bench.depth_use CKPT --triplets FOLDER [--split val] [--max-pairs 48] [--out F.json]
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import write_json

from .triplet_study import run_study, study_parser


def merger_shares(model, samples: list[dict]) -> dict:
    """Per merger (coarse, fine): the share of the map features it adds, and the relative change of the
    merged features when each window gets the next window's depth (`samples`: TripletDataset items)."""
    import torch

    img = torch.stack([x["image1"] for x in samples])
    dep = torch.stack([x["depth1"] for x in samples])
    sun = torch.stack([x["sun0"] for x in samples]) if model.config.needs_sun else None
    with torch.no_grad():
        feat_c, feat_f = model.backbone(img)
        own, other = model.encode_map(img, dep, sun=sun), model.encode_map(img, dep.roll(1, 0), sun=sun)
        raw = {"coarse": model.pos_encoding(feat_c), "fine": feat_f}
    return {k: {"merger_share": float((own[k] - raw[k]).norm() / raw[k].norm()),
                "other_depth_change": float((other[k] - own[k]).norm() / own[k].norm())} for k in raw}


@contextmanager
def ungated(model):
    """The model's gated mergers pass their output alone while inside (GeoMerger without a gate)."""
    mergers = [model.geo_merger_coarse, model.geo_merger_fine]
    gates = [m.gate for m in mergers]
    try:
        for m in mergers:
            m.gate = None
        yield model
    finally:
        for m, g in zip(mergers, gates, strict=True):
            m.gate = g


def _precision(matcher, arrays: list[dict], depths: list, suns: list) -> dict:
    from .sunval import score_pair

    s = [score_pair(matcher, a, d, sun) for a, d, sun in zip(arrays, depths, suns, strict=True)]
    with_gt = max(sum(x["with_gt"] for x in s), 1)
    return {"p1": sum(x["ok1"] for x in s) / with_gt, "p3": sum(x["ok3"] for x in s) / with_gt,
            "matches_per_pair": sum(x["matches"] for x in s) / len(s)}


def depth_use(checkpoint: Path, triplets: Path, split: str = "val", max_pairs: int = 48) -> dict:
    """P@1/P@3 px and matches per pair with the own, another window's and a flat depth; merger shares."""
    from geoloftr.checkpoints import read_checkpoint
    from geoloftr.train import spread
    from geoloftr.triplet_dataset import TripletDataset, depth_input_of
    from mbl.matchers import make_matcher

    if read_checkpoint(checkpoint)["model"] != "geoloftr":
        raise UserError(f"{checkpoint} holds a LoFTR, which has no depth input; give a Geo-LoFTR checkpoint")
    m = make_matcher("geoloftr", str(checkpoint))
    ds = TripletDataset(triplets, split=split, depth_input=m.depth_input)
    idx = spread(list(range(len(ds))), max_pairs)
    if len(idx) < 2:
        raise UserError(f"{triplets}: the {split} split has {len(idx)} triplets; need at least 2 to swap depths")
    arrays = [ds.arrays(i) for i in idx]
    own = [depth_input_of(a, m.depth_input) for a in arrays]
    suns = [ds.entries[i]["query_sun"] for i in idx]
    n = len(arrays)
    # the model's input only: the judge keeps each triplet's true geometry
    variants = {"own depth": (own, suns), "another window's depth": ([own[(j + 1) % n] for j in range(n)], suns),
                "flat DTM": ([np.ones_like(d) for d in own], suns)}
    if m.needs_sun:  # a depth branch shaded by the query's sun: the same depth lit from the other side
        variants["sun opposite"] = (own, [(el, (az + 180.0) % 360.0) for el, az in suns])
    rows = {}
    for name, (depths, lights) in variants.items():
        rows[name] = _precision(m, arrays, depths, lights)
        print(name, rows[name], flush=True)
    blanked = [{**a, "image1": np.zeros_like(a["image1"])} for a in arrays]
    with ungated(m.model):
        rows["depth alone"] = _precision(m, blanked, own, suns)
    print("depth alone", rows["depth alone"], flush=True)
    shares = merger_shares(m.model, [ds[i] for i in idx[:16]])
    mergers = {"coarse": m.model.geo_merger_coarse, "fine": m.model.geo_merger_fine}
    gates = {k: None if g.gate is None else float(g.gate.item()) for k, g in mergers.items()}  # None: ungated
    return {"checkpoint": str(checkpoint), "triplets": str(triplets), "split": split, "pairs": len(idx),
            "depth_input": m.depth_input, "precision": rows, "mergers": shares, "gates": gates}


def main() -> None:
    args = study_parser(__doc__, "our geoloftr checkpoint").parse_args()
    result = run_study(depth_use, args.checkpoint, args.triplets, args.split, args.max_pairs)
    print(result["mergers"], result["gates"])
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    main()
