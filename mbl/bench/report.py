"""An experiment's report from its rows: errors.csv, summary.md (the paper's numbers beside ours), PNGs."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import shlex
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path, read_json
from mbl.acceptance import RELIGHT_SUFFIX, TILT_SUFFIX, WRONG_M

from .experiments import AZ_LABEL, PROTOCOLS, Experiment, altitude_bins, get_experiment, in_bin
from .plots import accuracy_at, accuracy_plot, cdf_plot, display_name, errors_of
from .rows import ROW_FIELDS, read_rows


def condition_metrics(rows: list[dict]) -> dict:
    """n, @1 m, @5 m, median error (failures count as infinitely far), failure rate, and the share of
    the ok poses that are wrong (more than WRONG_M off: a false fix; NaN when none is ok)."""
    e = errors_of(rows)
    n = int(e.size)
    ok = [r for r in rows if r["status"] == "ok"]
    return {"n": n, "at1": accuracy_at(rows, 1.0), "at5": accuracy_at(rows, 5.0),
            "median_m": float(np.median(e)) if n else math.nan,
            "failed": float(np.mean([r["status"] != "ok" for r in rows])) if n else math.nan,
            "wrong_ok": float(np.mean([r["error_m"] > WRONG_M for r in ok])) if ok else math.nan}


def _pct(v: float) -> str:
    return "-" if math.isnan(v) else f"{100 * v:.0f}%"


def _metres(v: float) -> str:
    return "-" if math.isnan(v) else ("failed" if math.isinf(v) else f"{v:.2f}")


def write_errors_csv(path: Path, rows: list[dict], fields: tuple[str, ...]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r.get(k) is None else r[k] for k in fields})
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())


def command_of(config: dict, out: Path, experiment: str, conditions: tuple[str, ...] = (),
               weights: dict[str, str] | None = None) -> str:
    """The command line that reproduces a results folder (the protocol's overrides, if any, noted);
    `conditions`: the folder's, named unless they are all of the experiment's; `weights`: the
    checkpoints its run chose (`weights_options`)."""
    p = config["protocol"]
    named = json.loads(json.dumps(PROTOCOLS[p["name"]].to_dict()))  # as stored: tuples become lists
    overrides = sorted(k for k in p if k not in ("queries", "site_seed") and p[k] != named[k])
    seed = f"--site-seed {p['site_seed']} " if p["site_seed"] != named["site_seed"] else ""
    cmd = (f"mars-mbl bench accuracy --experiment {experiment} --protocol {p['name']} {seed}"
           + (f"--conditions {','.join(conditions)} " if conditions else "")
           + f"--queries {p['queries']} --matchers {','.join(config['matchers'])} "
           + "".join(f"--weights {shlex.quote(f'{m}={w}')} " for m, w in sorted((weights or {}).items()))
           + f"--out {out}")
    return cmd + (f"  (plus library overrides of {', '.join(overrides)})" if overrides else "")


def _named_conditions(exp: Experiment) -> tuple[str, ...]:
    """The conditions a report covers, when they are not all of its experiment's (else none: the default)."""
    if exp.parts:
        return ()
    keys = tuple(c.key for c in exp.conditions)
    return () if set(keys) == {c.key for c in get_experiment(exp.name).conditions} else keys


def write_report(folder: Path, sources: list[Path], exp: Experiment, asked: tuple[str, ...] = ()) -> dict:
    """errors.csv, summary.md and the plots of `exp` into `folder`, from the rows of `sources`
    (the folder itself, or for an analysis such as altitude the folders of its parts). The report covers
    the conditions that hold rows and those a run `asked` for: runs may add conditions to a folder
    one `--conditions` at a time, and a merge asks for none."""
    configs = []
    for src in sources:
        if not (src / "config.json").exists():
            raise UserError(f"{src}: no config.json; it is not a `mars-mbl bench accuracy` results folder")
        configs.append(read_json(src / "config.json"))
    rows = [r for src in sources for r in read_rows(src)]
    if not exp.parts:
        covered = {r["condition"] for r in rows} | set(asked)
        exp = dataclasses.replace(exp, conditions=tuple(c for c in get_experiment(exp.name).conditions
                                                        if c.key in covered))
    order = {c.key: k for k, c in enumerate(exp.conditions)}
    matchers = list(dict.fromkeys(m for cfg in configs for m in cfg["matchers"]))
    rows.sort(key=lambda r: (r["experiment"], order.get(r["condition"], 0), matchers.index(r["matcher"])
                             if r["matcher"] in matchers else 0, r["query"]))
    folder.mkdir(parents=True, exist_ok=True)
    write_errors_csv(folder / "errors.csv", rows, ROW_FIELDS)
    present = [m for m in matchers if any(r["matcher"] == m for r in rows)]
    queries = configs[0]["protocol"]["queries"]
    bins = altitude_bins(tuple(configs[0]["protocol"]["altitude_m"]))
    expected = len(exp.conditions) * queries * len(present)
    plots = _plots(folder, rows, exp, present, bins)
    summary = _summary(folder, rows, exp, configs, present, bins, plots, expected)
    with atomic_path(folder / "summary.md") as tmp:
        tmp.write_text(summary)
    return {"errors": str(folder / "errors.csv"), "summary": str(folder / "summary.md"),
            "plots": [str(folder / p) for p in plots], "rows": len(rows), "expected_rows": expected}


def _plots(folder: Path, rows, exp: Experiment, matchers, bins) -> list[str]:
    if not rows:
        return []
    groups = {"sun-el": ("el", "map sun elevation EL [deg]", 40.0),
              "sun-az": ("az", "map sun azimuth AZ [deg, counterclockwise from east]", 0.0),
              "martian-day": ("lmst", "query LMST [h] (map at 15:00)", 15.0)}
    made = []
    parts = exp.parts or (exp.name,)
    if not exp.parts:
        cdf_plot(rows, list(exp.conditions), matchers, folder / "cdf.png", exp.title)
        made.append("cdf.png")
    for part in parts:
        suffix, x_label, marker = groups[part]
        conds = [c for c in exp.conditions if any(r["experiment"] == part and r["condition"] == c.key for r in rows)]
        if not conds:
            continue
        name = f"at1m_vs_{suffix}.png"
        part_rows = [r for r in rows if r["experiment"] == part]
        accuracy_plot(part_rows, conds, matchers, folder / name, x_label,
                      f"{exp.title}: @1 m per altitude bin", marker, bins=bins)
        made.append(name)
    return made


def _at_a_glance(rows, exp: Experiment, matchers) -> list[str]:
    """One line per condition, one column per matcher: localized within 1 m of n (median error)."""
    # the sun columns that vary between conditions (martian-day: the query's; sun-el, sun-az: the map's)
    suns = [(name, attr) for name, attr in (("query sun", "query_sun"), ("map sun", "map_sun"))
            if len({getattr(c, attr) for c in exp.conditions}) > 1]
    lines = ["## @1 m at a glance", "", "Within 1 m of n queries (median error of those localized, m).", "",
             "| condition | " + "".join(f"{name} | " for name, _ in suns) + " | ".join(map(display_name, matchers)) + " |",
             "| --- | " + "--- | " * len(suns) + " | ".join("---" for _ in matchers) + " |"]
    for c in exp.conditions:
        cells = []
        for m in matchers:
            sel = [x for x in rows if x["condition"] == c.key and x["matcher"] == m]
            ok = [x["error_m"] for x in sel if x["status"] == "ok"]
            cells.append("" if not sel else f"{round(accuracy_at(sel, 1.0) * len(sel))}/{len(sel)}"
                         + (f" ({np.median(ok):.2f})" if ok else ""))
        lines.append(f"| {c.key} | " + "".join(f"{getattr(c, attr).label()} | " for _, attr in suns)
                     + " | ".join(cells) + " |")
    return lines + [""]


def _weights_of(rows) -> dict[str, list[tuple[str, bool]]]:
    """Per learned matcher (variants apart), the checkpoints its rows ran with, each with whether a run
    chose it (`--weights`): one other than the variant takes by default (the shipped one, the relit one
    for relit maps)."""
    from mbl.matchers import LEARNED
    from mbl.matchers.loftr import shipped_checkpoint

    defaults, used = {}, {}
    for r in rows:
        base, relit = r["matcher"].partition("+")[0], RELIGHT_SUFFIX in r["matcher"]
        if base not in LEARNED or not r.get("weights"):
            continue
        if (base, relit) not in defaults:
            shipped = shipped_checkpoint(base, relit)
            defaults[base, relit] = None if shipped is None else shipped.resolve()
        chosen = Path(r["weights"]).resolve() != defaults[base, relit]
        used.setdefault(r["matcher"], {})[r["weights"]] = chosen
    return {m: sorted(ws.items()) for m, ws in used.items()}


def weights_options(rows) -> dict[str, str]:
    """The `--weights MATCHER=CKPT` that reproduce a folder's rows (one checkpoint serves a matcher's
    variants; a folder never mixes two under one name: `open_results`)."""
    return {m.partition("+")[0]: w for m, ws in _weights_of(rows).items() for w, chosen in ws if chosen}


def _weights_lines(rows) -> list[str]:
    """The checkpoint each learned matcher ran with: a row's name alone (Geo-LoFTR beside the paper's
    number) does not say which weights made it."""
    used = _weights_of(rows)
    if not used:
        return []
    named = [f"{m}: {w} (--weights)" if chosen else f"{m}: shipped {Path(w).name}"
             for m, ws in used.items() for w, chosen in ws]
    return ["- Checkpoints: " + "; ".join(named) + "."]


def _summary(folder: Path, rows, exp: Experiment, configs, matchers, bins, plots, expected) -> str:
    cfg = configs[0]
    p = cfg["protocol"]
    site = cfg["renders"]["site"]
    r = cfg["renders"]["render"]
    lines = [f"# {exp.name}: {exp.title}", "", f"Made by: `{command_of(cfg, folder.parent, exp.name, _named_conditions(exp), weights_options(rows))}`", "",
        f"- Site: synthetic benchmark site (seed {site['seed']}, never used for training), {site['size_m']:g} m "
        f"square, centred at {site['center_lat']} N {site['center_lon']} E; ortho baked at LMST "
        f"{site['bake_sun']['lmst']} ({site['bake_sun']['elevation_deg']:.1f} EL).",
        f"- Queries: {p['queries']} per condition, nadir, {p['altitude_m'][0]:g}-{p['altitude_m'][1]:g} m above "
        f"ground, {p['camera']['width']}x{p['camera']['height']} px; maps {p['map_res_m']:g} m/px; renders "
        f"{r['engine']} {r['samples']} spp.",
        f"- Localization: search area {p['search_size_m']:g} m square centred on the true position (as in the "
        f"paper), clipped to the map; the map's product DTM as elevation.",
        f"- Sun angles: {AZ_LABEL}; compass azimuths are in errors.csv (*_az_deg) beside the paper's "
        "(*_paper_az_deg).",
        f"- Rows: {len(rows)} of {expected} expected" + (" (incomplete: rerun or merge the missing shards)"
                                                          if len(rows) < expected else "") + ".",
        "- Paper column: the paper's @1 m (HiRISE Jezero, 500 queries) where it states one; Geo-LoFTR = "
        "geoloftr, Fine-LoFTR = loftr, SIFT = sift.",
        *(["- NAME+relight: NAME on the map relit from its render sun to the query's from the product DTM "
           "(`localize --relight`, docs/relight.md); the paper has no such baseline."]
          if any(RELIGHT_SUFFIX in m for m in matchers) else []),
        *_weights_lines(rows),
        *([f"- NAME+tilt: PnP given the camera's attitude as an IMU measures it (the true pitch and roll plus "
           f"{p.get('tilt_noise_deg', '?')} deg of noise per axis, 1 sigma; `localize --tilt-prior`); the paper's PnP "
           "has no attitude."] if any(m.endswith(TILT_SUFFIX) for m in matchers) else []),
        "",
        *_at_a_glance(rows, exp, matchers),
        "## Accuracy per condition",
        "",
        f"Wrong ok: the share of the poses marked ok that are more than {WRONG_M:g} m off (false fixes).",
        "",
        "| condition | query sun | map sun | matcher | n | @1 m | @5 m | wrong ok | median error [m] | failed | paper @1 m |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for c in exp.conditions:
        for m in matchers:
            sel = [x for x in rows if x["condition"] == c.key and x["matcher"] == m]
            if not sel:
                continue
            k = condition_metrics(sel)
            lines.append(f"| {c.key} | {c.query_sun.label()} | {c.map_sun.label()} | {display_name(m)} | {k['n']} | "
                         f"{_pct(k['at1'])} | {_pct(k['at5'])} | {_pct(k['wrong_ok'])} | {_metres(k['median_m'])} | "
                         f"{_pct(k['failed'])} | "
                         f"{c.paper.get(m, '')} |")
    lines += ["", "## @1 m per altitude bin", "",
              "| condition | matcher | " + " | ".join(f"{lo:.4g}-{hi:.4g} m" for lo, hi in bins) + " |",
              "| --- | --- | " + " | ".join("---" for _ in bins) + " |"]
    for c in exp.conditions:
        for m in matchers:
            sel = [x for x in rows if x["condition"] == c.key and x["matcher"] == m]
            if not sel:
                continue
            cells = []
            for b in bins:
                inb = [x for x in sel if in_bin(x["altitude_m"], b, bins)]
                cells.append(f"{_pct(accuracy_at(inb, 1.0))} ({len(inb)})")
            lines.append(f"| {c.key} | {display_name(m)} | " + " | ".join(cells) + " |")
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(lines) + "\n"
