"""`mars-mbl bench accept`: calibrate what "ok" means from benchmark rows (issue 14).

Every `bench accuracy` row with a pose, accepted or refused, carries its evidence and its distance to the
truth (`pose_error_m`). From those rows, pooled over matchers and conditions:
- a logistic model of P(pose within WRONG_M | evidence), the `confidence` localize reports;
- per matcher and acceptance level, the lowest confidence threshold at which the share of accepted
  poses that are wrong stays at the level's target (strict 0.1%, default 1%, permissive 5%), among the
  poses that pass the plausibility tests, never below the pooled threshold `*` (which serves matchers
  without rows): with a handful of poses a matcher's own threshold says little, the pool more. A
  matcher is named as `localize` will name it (`mbl.acceptance.calibrated_name`): the bench's
  NAME+sfs+relight[+tilt] rows count as NAME+relight[+tilt], since a refined DTM is just a DTM to localize.
It writes accept.json (the calibration, in the format of mbl/acceptance.json, with the folders it was fitted
on), accept.md (the operating points, each with the 95% upper bound below and whether it shows the level's
target) and accept.png (share of right poses kept vs share of wrong poses
accepted, one line per matcher).

`check_accept` fits nothing: it judges rows with the installed calibration and gives, per matcher, the share
of the poses marked ok that are wrong and its one-sided 95% upper bound (Clopper-Pearson), which is what
shows the 1% target on poses the calibration never saw. None wrong of n ok bounds the rate at about 3/n, so
showing 1% takes some 300 ok poses of a matcher. `--install` is refused where the fit's own poses, pooled,
do not show the default level's 1%.

A row counts once however many of the folders hold it (`mbl.bench.rows.read_results`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

import mbl.acceptance as acceptance
from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path, write_json
from mbl.acceptance import (
    ACCEPT_LEVELS,
    CALIBRATION_FILE,
    FEATURES,
    WRONG_M,
    calibrated_name,
    confidence_features,
    implausible,
)

from .plots import display_name
from .rows import evidence_of, judged, read_results

TARGETS = {"strict": 0.001, "default": 0.01, "permissive": 0.05}  # share of ok poses that may be wrong
MIN_CONFIDENCE = {"strict": 0.9, "default": 0.5, "permissive": 0.2}  # never below, whatever the rows say
L2 = 1.0  # ridge on the logistic weights: the rows are a few hundred
BOUND_CONFIDENCE = 0.95  # of the upper bound on the share of ok poses that are wrong


def calibration_rows(folders: list[Path]) -> list[dict]:
    """Rows with a pose (accepted or refused) and its evidence, from bench accuracy folders, each row once
    (a folder given twice, or a merged folder with its shards, would count its poses twice)."""
    for f in folders:
        if not (Path(f) / "rows").is_dir():
            raise UserError(f"{f}: not a bench accuracy folder (no rows/); pass folders `bench accuracy` wrote")
    rows = [r for r in read_results(folders, judge_rows=False)
            if r.get("pose_error_m") is not None and r.get("ev_tilt_deg") is not None]
    if not rows:
        raise UserError("no rows with a pose and its evidence in " + ", ".join(map(str, folders)) +
                        "; rerun bench accuracy with this version (older rows lack pose_error_m)")
    return rows


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = L2, iterations: int = 100) -> tuple[np.ndarray, float]:
    """Ridge logistic regression by Newton's method; weights on standardized features, returned in raw
    units (coef, intercept)."""
    mu, sd = X.mean(axis=0), X.std(axis=0)
    sd[sd == 0] = 1.0
    Z = np.hstack([(X - mu) / sd, np.ones((len(X), 1))])
    w = np.zeros(Z.shape[1])
    reg = np.full(Z.shape[1], l2)
    reg[-1] = 1e-6  # the intercept is (almost) not shrunk; the epsilon keeps separable rows solvable
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(Z @ w, -50, 50)))
        grad = Z.T @ (p - y) + reg * w
        H = (Z * (p * (1 - p))[:, None]).T @ Z + np.diag(reg)
        step = np.linalg.solve(H, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    coef = w[:-1] / sd
    return coef, float(w[-1] - coef @ mu)


def lowest_threshold(conf: np.ndarray, wrong: np.ndarray, target: float, floor: float) -> float:
    """The lowest threshold t >= floor with at most `target` of the poses with confidence >= t wrong
    (at most floor(target * n_ok) of them, so with few poses: none)."""
    for t in np.unique(np.concatenate([[floor], conf[conf >= floor]])):
        ok = conf >= t
        if wrong[ok].sum() <= math.floor(target * ok.sum()):
            return float(t)
    return 1.0


def calibrate(rows: list[dict]) -> dict:
    """The calibration (mbl/acceptance.json's format) plus per-matcher curves and operating points."""
    X = np.array([confidence_features(evidence_of(r)) for r in rows])
    err = np.array([r["pose_error_m"] for r in rows], float)
    if (err <= WRONG_M).all() or (err > WRONG_M).all():
        raise UserError(f"all {len(rows)} poses are {'right' if (err <= WRONG_M).all() else 'wrong'}: calibration "
                        "needs both; add rows under harder suns (other experiments or conditions)")
    coef, intercept = fit_logistic(X, (err <= WRONG_M).astype(float))
    model = {"coef": [round(float(c), 6) for c in coef], "intercept": round(intercept, 6)}
    conf = 1.0 / (1.0 + np.exp(-np.clip(X @ coef + intercept, -50, 50)))  # `confidence` of each row
    wrong = err > WRONG_M
    ok_plaus = np.array([implausible(evidence_of(r)) is None for r in rows])
    names = np.array([calibrated_name(r["matcher"]) for r in rows])  # as localize will judge them
    matchers = sorted(set(names))
    levels: dict[str, dict[str, float]] = {lv: {} for lv in ACCEPT_LEVELS}
    for lv in ACCEPT_LEVELS:
        pooled = lowest_threshold(conf[ok_plaus], wrong[ok_plaus], TARGETS[lv], MIN_CONFIDENCE[lv])
        levels[lv]["*"] = pooled
        for m in matchers:
            sel = ok_plaus & (names == m)
            if sel.any():
                levels[lv][m] = max(pooled, lowest_threshold(conf[sel], wrong[sel], TARGETS[lv], pooled))
    for key in levels["default"]:  # a looser level never asks for more (the candidates are observed values)
        levels["permissive"][key] = min(levels["permissive"][key], levels["default"][key])
        levels["strict"][key] = max(levels["strict"][key], levels["default"][key])
    points = {}
    for m in matchers:
        sel = names == m
        c, w, p = conf[sel], wrong[sel], ok_plaus[sel]
        points[m] = {"poses": int(sel.sum()), "right": int((~w).sum()), "wrong": int(w.sum()), "levels": {}}
        for lv in ACCEPT_LEVELS:
            t = levels[lv].get(m, levels[lv]["*"])
            ok = p & (c >= t)
            points[m]["levels"][lv] = {
                "threshold": round(t, 4), "ok": int(ok.sum()), "ok_wrong": int((ok & w).sum()),
                "right_kept": _share((ok & ~w).sum(), (~w).sum()), "wrong_accepted": _share((ok & w).sum(), w.sum()),
                "wrong_ok": _share((ok & w).sum(), ok.sum()), "bound": _bound((ok & w).sum(), ok.sum())}
    pooled = {}  # every matcher at its own threshold: what localize's "ok" claims over the whole sample
    for lv in ACCEPT_LEVELS:
        n, bad = (sum(pt["levels"][lv][k] for pt in points.values()) for k in ("ok", "ok_wrong"))
        pooled[lv] = {"ok": n, "ok_wrong": bad, "bound": _bound(bad, n)}
    cal = {"features": list(FEATURES), "wrong_m": WRONG_M, "targets": TARGETS, "model": model,
           "levels": {lv: {k: round(v, 4) for k, v in d.items()} for lv, d in levels.items()},
           "rows": len(rows)}
    return {"calibration": cal, "points": points, "pooled": pooled, "conf": conf, "wrong": wrong, "plausible": ok_plaus,
            "matcher": list(names)}


def _share(a, b) -> float | None:
    return None if b == 0 else round(float(a) / float(b), 4)


def _bound(wrong, ok) -> float | None:
    return None if ok == 0 else round(wrong_rate_bound(int(wrong), int(ok)), 4)


def _shown(bound: float | None, level: str) -> str:
    return "-" if bound is None else ("yes" if bound <= TARGETS[level] else "no")


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def report(res: dict, sources: list[Path]) -> str:
    cal = res["calibration"]
    lines = ["# Pose acceptance, calibrated", "",
             f"{cal['rows']} poses (accepted or refused by the localizer) from {', '.join(map(str, sources))}; "
             f"wrong = more than {WRONG_M:g} m from the truth. Confidence: a logistic model of the evidence "
             f"({'; '.join(FEATURES)}), fitted on all of them.", "",
             f"The bound is the one-sided {BOUND_CONFIDENCE:.0%} upper bound on the share of ok poses that are wrong; "
             "a level's target (" + ", ".join(f"{lv} {t:.1%}" for lv, t in TARGETS.items()) + ") is shown where the "
             "bound is at or below it. With none wrong that takes about 3000, 300 and 60 ok poses; with fewer, the "
             "thresholds are a guess the sample cannot check.", "",
             "| matcher | poses | right / wrong | level | threshold | ok | right kept | wrong accepted | wrong among ok "
             "| bound | target shown |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m, pt in res["points"].items():
        for lv, v in pt["levels"].items():
            lines.append(f"| {display_name(m)} | {pt['poses']} | {pt['right']} / {pt['wrong']} | {lv} | "
                         f"{v['threshold']:.2f} | {v['ok']} | {_pct(v['right_kept'])} | {_pct(v['wrong_accepted'])} | "
                         f"{_pct(v['wrong_ok'])} | {_pct(v['bound'])} | {_shown(v['bound'], lv)} |")
    lines += ["", "Pooled, each matcher at its threshold: " + "; ".join(
        f"{lv} {v['ok']} ok, {v['ok_wrong']} wrong, bound {_pct(v['bound'])} (target shown: {_shown(v['bound'], lv)})"
        for lv, v in res["pooled"].items()) + ". `--install` needs the default level's shown.",
              "", "Thresholds per level (`*`: pooled, for matchers without rows): " + "; ".join(f"{lv} {d}" for lv, d in cal["levels"].items()), "",
              "![share of right poses kept vs share of wrong poses accepted](accept.png)", ""]
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    names = np.array(res["matcher"])
    for m, pt in res["points"].items():
        sel = names == m
        c, w, p = res["conf"][sel], res["wrong"][sel], res["plausible"][sel]
        if w.all() or (~w).all():
            continue  # no curve without both kinds of pose
        ts = np.concatenate([[-1.0], np.unique(c), [2.0]])
        x = [((c >= t) & p & w).sum() / w.sum() for t in ts]
        y = [((c >= t) & p & ~w).sum() / (~w).sum() for t in ts]
        (line,) = ax.plot(x, y, label=f"{display_name(m)} ({pt['right']} right, {pt['wrong']} wrong)")
        d = pt["levels"]["default"]
        ax.plot([d["wrong_accepted"] or 0.0], [d["right_kept"] or 0.0], "o", color=line.get_color())
    ax.set_xlabel(f"share of wrong poses (> {WRONG_M:g} m) accepted")
    ax.set_ylabel("share of right poses kept")
    ax.set_title("Pose acceptance by confidence threshold (dot: default level)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def run_accept(folders: list[str | os.PathLike], out: str | os.PathLike, install: bool = False) -> dict:
    """Calibrate from `folders`, write accept.json/.md/.png to `out`; `install`: also replace the
    calibration localize uses (mbl/acceptance.json)."""
    sources = [Path(f) for f in folders]
    res = calibrate(calibration_rows(sources))
    if install:
        check_installable(res)
    res["calibration"]["sources"] = [str(p) for p in sources]  # what a check must not count as out of sample
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "accept.json", res["calibration"])
    with atomic_path(out / "accept.md") as tmp:
        Path(tmp).write_text(report(res, sources))
    plot(res, out / "accept.png")
    if install:
        write_json(CALIBRATION_FILE, res["calibration"])
    return res


def check_installable(res: dict) -> None:
    """Refuse to install a calibration whose own sample cannot show the default level's target: every
    localize would then claim a 1% it was never shown to hold."""
    p, target = res["pooled"]["default"], TARGETS["default"]
    if p["bound"] is None or p["bound"] > target:
        raise UserError(f"--install refused: the fit has {p['ok']} ok poses at the default level ({p['ok_wrong']} wrong), "
                        f"too few to show its {target:.0%} target (95% bound {_pct(p['bound'])}); installing needs about "
                        "300 (more where some are wrong): add rows, or leave out --install to read the fit")


def wrong_rate_bound(wrong: int, ok: int, level: float = BOUND_CONFIDENCE) -> float:
    """One-sided Clopper-Pearson upper bound on the rate of wrong poses among ok ones, `wrong` of `ok` seen."""
    from scipy.stats import beta

    return 1.0 if wrong >= ok else float(beta.ppf(level, wrong + 1, ok - wrong))


def check_rows(rows: list[dict], level: str = "default") -> dict:
    """Per matcher (as localize names it) and pooled: the rows, the poses marked ok at `level` by the installed
    calibration, those more than WRONG_M off, their share and its upper bound."""
    by: dict[str, list[dict]] = {}
    for r in rows:
        by.setdefault(calibrated_name(r["matcher"]), []).append(judged(r, level))
    by = dict(sorted(by.items()))
    by["all"] = [r for rs in by.values() for r in rs]
    table = {}
    for m, rs in by.items():
        ok = [r for r in rs if r["status"] == "ok"]
        wrong = sum(r["error_m"] > WRONG_M for r in ok)
        table[m] = {"rows": len(rs), "ok": len(ok), "wrong": int(wrong), "wrong_ok": _share(wrong, len(ok)),
                    "bound": None if not ok else round(wrong_rate_bound(wrong, len(ok)), 4)}
    return table


def check_report(table: dict, level: str, sources: list[Path], in_sample: list[Path]) -> str:
    target = TARGETS[level]
    lines = ["# Pose acceptance, checked", "",
             f"Rows of {', '.join(map(str, sources))}, judged by the installed calibration at level `{level}` "
             f"(target: at most {target:.1%} of the ok poses more than {WRONG_M:g} m off). The bound is the one-sided "
             f"{BOUND_CONFIDENCE:.0%} upper bound on that share; the target is shown where the bound is below it.", ""]
    if in_sample:
        lines += [f"In sample (the calibration was fitted on them, so they do not test it): {', '.join(map(str, in_sample))}.", ""]
    lines += ["| matcher | rows | ok | wrong among ok | share | upper bound | target shown |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for m, t in table.items():
        shown = "-" if t["bound"] is None else ("yes" if t["bound"] <= target else "no")
        lines.append(f"| {'all' if m == 'all' else display_name(m)} | {t['rows']} | {t['ok']} | {t['wrong']} | "
                     f"{_pct(t['wrong_ok'])} | {_pct(t['bound'])} | {shown} |")
    return "\n".join(lines + [""])


def check_accept(folders: list[str | os.PathLike], out: str | os.PathLike, level: str = "default") -> dict:
    """Judge the rows of `folders` by the installed calibration at `level` (one of ACCEPT_LEVELS); write
    accept-check.json/.md to `out`."""
    sources = [Path(f) for f in folders]
    fitted_on = {Path(s).resolve() for s in acceptance.calibration().get("sources", [])}
    in_sample = [f for f in sources if f.resolve() in fitted_on]
    table = check_rows(calibration_rows(sources), level)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "accept-check.json", {"level": level, "target": TARGETS[level], "bound_confidence": BOUND_CONFIDENCE,
                                           "sources": [str(p) for p in sources], "in_sample": [str(p) for p in in_sample],
                                           "matchers": table})
    text = check_report(table, level, sources, in_sample)
    with atomic_path(out / "accept-check.md") as tmp:
        Path(tmp).write_text(text)
    return {"table": table, "in_sample": in_sample, "report": text}
