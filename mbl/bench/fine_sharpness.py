"""Calibrate the fine stage's sharpness of a LoFTR / Geo-LoFTR checkpoint on held-out triplets.

The fine stage places each match at the expectation of a softmax heat map over its 5x5 window. After a
short training the heat map is still flat, so the expectation is pulled towards the window's centre;
multiplying its logits by k > 1 at inference (`ModelConfig.fine_sharpness`) undoes part of that, as
temperature scaling calibrates a classifier. For each k: match precision at 1 and 3 px on a split of
a triplets folder (the renderer's geometry is the judge); with --write, the checkpoint with the k of the
best P@1 px in its config (weights unchanged).

    .venv/bin/python -m mbl.bench.fine_sharpness CKPT --triplets FOLDER [--split val] [--ks 1,2,3,4,6] \
        [--max-pairs N] [--write OUT.pt] [--out docs/results/fine-sharpness/NAME.json]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from martian_cli.fileio import write_json


def precision_by_sharpness(checkpoint: Path, triplets: Path, split: str, ks: list[float],
                           max_pairs: int | None = None) -> list[dict]:
    """[{k, matches, p1, p3}] over the triplets of `split` (at most `max_pairs`, spread over it), each
    pair scored as `bench sun-val` scores it."""
    from geoloftr.checkpoints import read_checkpoint
    from geoloftr.train import spread
    from geoloftr.triplet_dataset import TripletDataset
    from mbl.matchers import make_matcher

    from .sunval import score_pair

    ds = TripletDataset(triplets, split=split)
    idx = spread(list(range(len(ds))), max_pairs) if max_pairs else list(range(len(ds)))
    m = make_matcher(read_checkpoint(checkpoint)["model"], str(checkpoint))
    rows = []
    for k in ks:
        m.model.fine_matching.sharpness = k
        scores = [score_pair(m, ds.arrays(i), query_sun=ds.entries[i]["query_sun"]) for i in idx]
        with_gt = max(sum(s["with_gt"] for s in scores), 1)
        rows.append({"k": k, "matches": sum(s["with_gt"] for s in scores),
                     "p1": sum(s["ok1"] for s in scores) / with_gt, "p3": sum(s["ok3"] for s in scores) / with_gt})
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", type=Path, help="our loftr/geoloftr checkpoint")
    ap.add_argument("--triplets", type=Path, required=True, help="a triplets folder (relit for a relit model)")
    ap.add_argument("--split", default="val", help="val (held out by query), train or all")
    ap.add_argument("--ks", default="1,2,3,4,6", help="comma-separated sharpness values to try")
    ap.add_argument("--max-pairs", type=int, help="score at most this many triplets, spread over the split")
    ap.add_argument("--write", type=Path, help="write the checkpoint with the best k here")
    ap.add_argument("--out", type=Path, help="write the table as JSON here")
    args = ap.parse_args()
    rows = precision_by_sharpness(args.checkpoint, args.triplets, args.split, [float(v) for v in args.ks.split(",")],
                                  args.max_pairs)
    best = max(rows, key=lambda r: r["p1"])
    if args.out:
        write_json(args.out, {"checkpoint": str(args.checkpoint), "triplets": str(args.triplets),
                              "split": args.split, "pairs": args.max_pairs, "rows": rows, "best_k": best["k"]})
    if args.write:
        from geoloftr.checkpoints import model_of, read_checkpoint, save_checkpoint

        ckpt = read_checkpoint(args.checkpoint)
        model = model_of(ckpt, args.checkpoint)
        model.config = dataclasses.replace(model.config, fine_sharpness=best["k"])
        save_checkpoint(args.write, model, ckpt["config_name"], ckpt["extra"])
        print(f"wrote {args.write} with fine_sharpness {best['k']:g}")


if __name__ == "__main__":
    main()
