"""`mars-mbl bench sun-val`: every matcher on the same held-out triplets, binned by the sun change.

Localization with a handful of queries per condition cannot rank matchers; match precision on many
(query, map window) pairs can, cheaply. The triplets come from renders of a benchmark site (seed 100+,
never trained on) whose queries and maps are lit by many suns (`configs/bench_val_dataset.toml`); each
triplet carries its two suns (`make-triplets` records them). Every matcher sees the same windows:
`image0`, `image1` and, for Geo-LoFTR, `depth1`, exactly as stored (the preprocessing localize uses).
With a second folder of the same triplets made with `make-triplets --relight`, every matcher also runs
as `NAME+relight` on the relit windows.

The renderer's geometry is the judge: a match is right at 1 / 3 px when the true warp of its query
keypoint lands that close to its window keypoint (matches without a true warp, e.g. occluded, are not
counted). Bins: |dAZ| (the azimuth change) to the nearest 45 deg, and the map's sun elevation.

Writes OUT/sun_val.json (per triplet and matcher: matches, with ground truth, right at 1 / 3 px),
OUT/sun_val.md (tables) and OUT/sun_val.png (precision at 3 px vs |dAZ| and vs map elevation). A rerun
into the same OUT keeps the rows of every matcher it already scored with the same weights on the same
triplets, so adding a checkpoint to a table costs only that checkpoint.
"""

from __future__ import annotations

import os
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path, write_json
from martian_cli.progress import progress_bar
from mbl.acceptance import RELIGHT_SUFFIX

from .plots import _save, display_name, line_style


def _dataset(folder: str | os.PathLike):
    from geoloftr.triplet_dataset import TripletDataset

    return TripletDataset(folder, split="all")  # refuses triplets without suns (made by an older version)


def _same_triplets(plain, relit, folder) -> None:
    key = [(e["query"], e["map"], tuple(e["window"])) for e in plain.entries]
    if [(e["query"], e["map"], tuple(e["window"])) for e in relit.entries] != key:
        raise UserError(f"{folder}: not the same triplets as the plain folder (make both from the same renders "
                        "with the same options, the relit one with --relight)")
    if not relit.meta.get("relight"):
        raise UserError(f"{folder}: was not made with `make-triplets --relight`")


def score_pair(matcher, arrays: dict, depth: np.ndarray | None = None, query_sun=None) -> dict:
    """Match one stored triplet (Geo-LoFTR given the depth its weights were trained on, or `depth`: an I_C
    of the same size for the model only, the truth still judging; `query_sun`, the triplet's, for a
    Geo-LoFTR that shades its depth by it); counts of matches, matches with a true warp, right at 1 and
    3 px."""
    import torch

    from geoloftr.triplet_dataset import depth_input_of
    from geoloftr.warp import GEOMETRY_KEYS, warp_query_to_window

    if matcher.uses_depth and depth is None:
        depth = depth_input_of(arrays, matcher.depth_input)
    if matcher.needs_sun:
        matcher.set_query_sun(query_sun)
    t = time.perf_counter()
    m = matcher.match(arrays["image0"], arrays["image1"], depth)
    seconds = time.perf_counter() - t
    out = {"matches": len(m), "with_gt": 0, "ok1": 0, "ok3": 0, "seconds": seconds}
    if len(m):
        sample = {k: torch.from_numpy(np.asarray(arrays[k], dtype=np.float32)) for k in GEOMETRY_KEYS}
        uv, valid = warp_query_to_window(sample, torch.from_numpy(m.kpts_query.astype(np.float32)))
        err = np.linalg.norm(uv.numpy() - m.kpts_window, axis=1)[valid.numpy()]
        out.update(with_gt=int(err.size), ok1=int((err < 1).sum()), ok3=int((err < 3).sum()))
    return out


def _bins(entry: dict) -> tuple[int, float]:
    from geoloftr.triplets import sun_change_bin

    return sun_change_bin(entry["sun_offset"]["az"], entry["map_sun"][0])


def summarize(rows: list[dict], key) -> dict:
    """{matcher: {bin: {P@1px, P@3px, matches per pair, right@3px per pair, pairs}}} over `key(row)`."""
    acc = defaultdict(lambda: defaultdict(lambda: np.zeros(5)))
    for r in rows:
        acc[r["matcher"]][key(r)] += [r["matches"], r["with_gt"], r["ok1"], r["ok3"], 1]
    out = {}
    for name, bins in acc.items():
        out[name] = {b: {"p1": v[2] / max(v[1], 1), "p3": v[3] / max(v[1], 1), "matches": v[0] / v[4],
                         "right3": v[3] / v[4], "pairs": int(v[4])} for b, v in sorted(bins.items())}
    return out


def run_sun_val(triplets: str | os.PathLike, out: str | os.PathLike, matchers: dict[str, tuple[str, str | None]],
                relit: str | os.PathLike | None = None, max_pairs: int | None = None,
                progress: bool = True) -> dict:
    """Score {label: (registry name, weights or None)} on every triplet of `triplets` (and, as
    `label+relight`, of `relit`); `max_pairs`: at most this many triplets, spread over the folder."""
    from geoloftr.train import spread
    from mbl.matchers import make_matcher

    if not matchers:
        raise UserError("name at least one matcher (--matcher NAME or --checkpoint LABEL=KIND:CKPT)")
    plain = _dataset(triplets)
    sets = [("", plain)]
    if relit is not None:
        rds = _dataset(relit)
        _same_triplets(plain, rds, relit)
        sets.append((RELIGHT_SUFFIX, rds))
    # one matcher per row label, built before any work (it fails early); on relit windows loftr/geoloftr
    # take the shipped weights trained on relit windows, as `localize --relight` does
    built = {label + suffix: make_matcher(name, weights, relit=bool(suffix))
             for suffix, _ in sets for label, (name, weights) in matchers.items()}
    # before any pair: a matcher that shades the DTM by the query's sun names the last one it was set to
    identities = {k: m.identity() for k, m in built.items()}
    idx = spread(list(range(len(plain))), max_pairs) if max_pairs else list(range(len(plain)))
    out = Path(out)
    done = _earlier_rows(out / "sun_val.json", triplets, relit, len(idx), identities)
    rows = [r for rows_of in done.values() for r in rows_of]
    todo = {k: m for k, m in built.items() if k not in done}
    with progress_bar(progress) as bar:
        task = bar.add_task("pairs x matchers", total=len(idx) * len(todo))
        for suffix, ds in sets:
            labels = [k for k in todo if k in {label + suffix for label in matchers}]
            for i in idx if labels else []:
                arrays, e = ds.arrays(i), ds.entries[i]
                d_az, map_el = _bins(e)
                for label in labels:
                    m = todo[label]
                    rows.append({"matcher": label, "triplet": e["index"], "query": e["query"],
                                 "map": e["map"], "d_az_bin": d_az, "map_el": map_el,
                                 "d_el": e["sun_offset"]["el"], **score_pair(m, arrays, query_sun=e["query_sun"])})
                    bar.advance(task)
    by_az = summarize(rows, lambda r: r["d_az_bin"])
    by_el = summarize(rows, lambda r: r["map_el"])
    result = {"triplets": str(triplets), "relit": None if relit is None else str(relit),
              "matchers": {k: {"name": m.name, "identity": identities[k]} for k, m in built.items()},
              "pairs": len(idx), "rows": rows,
              "by_d_az": {m: {str(b): v for b, v in bins.items()} for m, bins in by_az.items()},
              "by_map_el": {m: {str(b): v for b, v in bins.items()} for m, bins in by_el.items()}}
    write_json(out / "sun_val.json", result)
    with atomic_path(out / "sun_val.md") as tmp:
        Path(tmp).write_text(_markdown(result, by_az, by_el))
    _plot(out / "sun_val.png", by_az, by_el)
    return result


def _earlier_rows(path: Path, triplets, relit, pairs: int, identities: dict) -> dict[str, list[dict]]:
    """Rows of an earlier run into the same folder, per matcher label, where they still hold."""
    if not path.exists():
        return {}
    from martian_cli.fileio import read_json

    old = read_json(path)
    if (old.get("triplets"), old.get("relit"), old.get("pairs")) != (str(triplets), None if relit is None else str(relit), pairs):
        return {}
    keep = {k for k, i in identities.items() if old.get("matchers", {}).get(k, {}).get("identity") == i}
    out: dict[str, list[dict]] = {}
    for r in old.get("rows", []):
        if r["matcher"] in keep:
            out.setdefault(r["matcher"], []).append(r)
    return out


def _table(title: str, what: str, summary: dict, fmt) -> list[str]:
    bins = sorted({b for v in summary.values() for b in v})
    lines = [f"### {title}", "", f"| matcher | {' | '.join(what.format(b=b) for b in bins)} |",
             "| --- |" + " --- |" * len(bins)]
    for name, v in summary.items():
        lines.append(f"| {display_name(name)} | " + " | ".join(fmt(v[b]) if b in v else "" for b in bins) + " |")
    return lines + [""]


def _markdown(result: dict, by_az: dict, by_el: dict) -> str:
    pct = lambda s: f"{100 * s['p3']:.1f}%"  # noqa: E731
    lines = [f"# Match precision by sun change ({result['pairs']} triplets of {result['triplets']})", "",
             "Precision at 3 px over the matches with a true warp; the renderer's geometry is the judge.", ""]
    lines += _table("P@3px by azimuth change", "abs dAZ {b} deg", by_az, pct)
    lines += _table("P@3px by map sun elevation", "map EL {b:g}", by_el, pct)
    lines += _table("P@1px by azimuth change", "abs dAZ {b} deg", by_az, lambda s: f"{100 * s['p1']:.1f}%")
    lines += _table("Right matches (3 px) per pair by azimuth change", "abs dAZ {b} deg", by_az,
                    lambda s: f"{s['right3']:.1f}")
    lines += _table("Matches per pair by azimuth change", "abs dAZ {b} deg", by_az, lambda s: f"{s['matches']:.1f}")
    lines.append("Pairs per bin: " + ", ".join(f"{b} deg: {s['pairs']}" for b, s in next(iter(by_az.values())).items()))
    return "\n".join(lines) + "\n"


def _plot(path: Path, by_az: dict, by_el: dict) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4), layout="constrained")
    for ax, summary, xlabel in ((fig.add_subplot(1, 2, 1), by_az, "|dAZ| between query and map sun [deg]"),
                                (fig.add_subplot(1, 2, 2), by_el, "map sun elevation [deg]")):
        for name, bins in summary.items():
            xs = sorted(bins)
            ax.plot(xs, [100 * bins[x]["p3"] for x in xs], marker="o", label=display_name(name), **line_style(name))
        ax.set_xlabel(xlabel)
        ax.set_ylabel("match precision at 3 px [%]")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=8)
    _save(fig, path)
