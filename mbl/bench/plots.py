"""Figures like the paper's: CDFs of the localization error to 10 m, @1 m versus sun angle or LMST.

Matplotlib's object API (no pyplot state, no display needed); each PNG is written atomically.
A failed localization counts as an error larger than any on the axis.
"""

from __future__ import annotations

import math
import os

import numpy as np

from martian_cli.fileio import atomic_path

from .experiments import ALTITUDE_BINS_M, AZ_LABEL, Condition, in_bin

NAMES = {"geoloftr": "Geo-LoFTR", "loftr": "LoFTR", "sift": "SIFT", "disk-lg": "DISK+LightGlue",
         "aliked-lg": "ALIKED+LightGlue"}
COLORS = {"geoloftr": "tab:red", "loftr": "tab:blue", "sift": "tab:green", "disk-lg": "tab:purple",
          "aliked-lg": "tab:orange"}


def display_name(matcher: str) -> str:
    """Geo-LoFTR, SIFT+relight, ... (a variant keeps its suffix)."""
    base, plus, suffix = matcher.partition("+")
    return NAMES.get(base, base) + plus + suffix


def line_style(matcher: str) -> dict:
    """A matcher's colour; its relit variant (NAME+relight) in the same colour, dashed."""
    base, plus, _ = matcher.partition("+")
    return {"color": COLORS.get(base), "ls": "--" if plus else "-"}


def errors_of(rows: list[dict]) -> np.ndarray:
    """Position errors in metres, +inf for failures."""
    return np.array([math.inf if r["error_m"] is None else float(r["error_m"]) for r in rows], float)


def accuracy_at(rows: list[dict], threshold_m: float) -> float:
    """Share of queries localized within `threshold_m` (NaN with no rows)."""
    e = errors_of(rows)
    return float(np.mean(e <= threshold_m)) if e.size else math.nan


def _legend(axes, **kw) -> None:
    """The legend on the first panel that drew a labelled line (an empty altitude bin draws none)."""
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, **kw)
            return


def _save(fig, path: str | os.PathLike) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")


def _grid(n: int, ncols: int = 4):
    from matplotlib.figure import Figure

    ncols = min(ncols, n)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(3.6 * ncols, 3.0 * nrows + 0.6), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True, sharey=True).ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, list(axes[:n])


def cdf_plot(rows: list[dict], conditions: list[Condition], matchers: list[str], path: str | os.PathLike,
             title: str, max_error_m: float = 10.0) -> None:
    """One panel per condition: the fraction of queries with error <= x, x from 0 to `max_error_m`."""
    fig, axes = _grid(len(conditions))
    x = np.linspace(0.0, max_error_m, 201)
    for ax, c in zip(axes, conditions, strict=True):
        for m in matchers:
            e = errors_of([r for r in rows if r["condition"] == c.key and r["matcher"] == m])
            if e.size:
                ax.plot(x, (e[None, :] <= x[:, None]).mean(axis=1), label=display_name(m), **line_style(m))
        ax.set_title(f"map EL {c.map_sun.elevation_deg:.3g}, AZ {c.map_sun.paper_azimuth_deg:.4g}"
                     if c.query_sun.lmst is None else f"query LMST {c.query_sun.lmst}", fontsize=9)
        ax.set_xlim(0, max_error_m)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.set_xlabel("localization error [m]", fontsize=8)
        ax.set_ylabel("fraction of queries", fontsize=8)
    _legend(axes, loc="lower right")
    fig.suptitle(f"{title}\n{AZ_LABEL}", fontsize=9)
    _save(fig, path)


def accuracy_plot(rows: list[dict], conditions: list[Condition], matchers: list[str], path: str | os.PathLike,
                  x_label: str, title: str, x_marker: float | None = None, threshold_m: float = 1.0,
                  bins=ALTITUDE_BINS_M) -> None:
    """@1 m against each condition's x (map sun angle or query LMST): one panel per altitude bin."""
    fig, axes = _grid(len(bins), ncols=len(bins))
    order = sorted(conditions, key=lambda c: c.x)
    xs = [c.x for c in order]
    for ax, (lo, hi) in zip(axes, bins, strict=True):
        for m in matchers:
            ys = [accuracy_at([r for r in rows if r["condition"] == c.key and r["matcher"] == m
                               and in_bin(r["altitude_m"], (lo, hi), bins)], threshold_m) for c in order]
            if not all(math.isnan(y) for y in ys):
                ax.plot(xs, [100 * y for y in ys], marker="o", ms=3, label=display_name(m), **line_style(m))
        if x_marker is not None:
            ax.axvline(x_marker, ls="--", color="gray", lw=1)
        n = len({r["query"] for r in rows if in_bin(r["altitude_m"], (lo, hi), bins)})
        ax.set_title(f"altitude {lo:.4g}-{hi:.4g} m ({n} queries)", fontsize=9)
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.set_xlabel(x_label, fontsize=8)
        ax.set_ylabel(f"@{threshold_m:g} m accuracy [%]", fontsize=8)
    _legend(axes)
    fig.suptitle(f"{title}\n{AZ_LABEL}", fontsize=9)
    _save(fig, path)
