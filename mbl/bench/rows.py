"""Bench rows: one JSON line per (condition, query, matcher) under `<experiment>/rows/K-of-N.jsonl`, the
columns of errors.csv, and reading them back judged by the installed acceptance calibration. Written by
`accuracy`, read by `report`, `merge` and `accept`."""

from __future__ import annotations

import json
import os
from pathlib import Path

from martian_cli.errors import UserError
from martian_cli.fileio import read_user_json
from mbl.acceptance import TILT_SUFFIX, calibrated_name, confidence, judge

# localize's evidence about a pose (mbl.acceptance), kept per row to calibrate what "ok" may mean
EVIDENCE_KEYS = ("confidence", "inlier_ratio", "hull_share", "reprojection_rms_px", "windows_with_inliers", "runner_up_inliers",
                 "tilt_deg", "altitude_above_ground_m", "attitude_prior")

ROW_FIELDS = ("experiment", "condition", "query", "matcher", "status", "error_m", "error_xy_m", "error_z_m",
              "rotation_error_deg", "num_inliers", "num_matches", "runtime_s", "altitude_m",
              "query_sun_el_deg", "query_sun_az_deg", "query_sun_paper_az_deg", "query_lmst", "map",
              "map_sun_el_deg", "map_sun_az_deg", "map_sun_paper_az_deg", "reason", "weights", "relight_cache",
              *(f"ev_{k}" for k in EVIDENCE_KEYS), "position_sigma_m", "pose_error_m", "pose_error_xy_m",
              "pose_error_z_m", "pose_rotation_error_deg", "second_look_used", "second_look_inliers",
              "first_pose_error_m")
# how a run went, not what it found: the same row localized twice differs in these alone
RUN_FIELDS = ("runtime_s", "relight_cache")


def row_key(row: dict) -> tuple[str, int, str]:
    return (row["condition"], int(row["query"]), row["matcher"])


def evidence_of(row: dict) -> dict:
    """A row's evidence in localize's names (the `ev_` columns and the inlier count)."""
    ev = {k[3:]: v for k, v in row.items() if k.startswith("ev_")}
    ev["num_inliers"] = row["num_inliers"]
    ev["position_sigma_m"] = row.get("position_sigma_m")
    if ev.get("attitude_prior") is None:  # rows older than the column: a +tilt variant had the attitude
        ev["attitude_prior"] = str(row["matcher"]).endswith(TILT_SUFFIX)
    return ev


def judged(row: dict, level: str = "default") -> dict:
    """The row with its status, reason and errors under the installed acceptance calibration at `level`
    (mbl/acceptance.json). Rows keep the evidence and errors of every PnP pose (`pose_*`), so a new
    calibration re-judges them without a new localization; rows without them are returned as they are."""
    if row.get("pose_error_m") is None or row.get("ev_tilt_deg") is None:
        return row
    ev = evidence_of(row)
    ev["confidence"] = round(confidence(ev), 4)
    reason = judge(ev, calibrated_name(row["matcher"]), level)
    row = {**row, "ev_confidence": ev["confidence"]}
    if reason is None:
        row.update(status="ok", reason=None, error_m=row["pose_error_m"], error_xy_m=row["pose_error_xy_m"],
                   error_z_m=row["pose_error_z_m"], rotation_error_deg=row["pose_rotation_error_deg"])
    else:
        row.update(status="failed", reason=reason, error_m=None, error_xy_m=None, error_z_m=None,
                   rotation_error_deg=None)
    return row


def _is_row(row) -> bool:
    return (isinstance(row, dict) and isinstance(row.get("condition"), str) and isinstance(row.get("matcher"), str)
            and isinstance(row.get("query"), int))


def read_rows(folder: Path, judge_rows: bool = True) -> list[dict]:
    """All complete rows of a results folder (every shard's file; a torn last line is ignored), judged
    by the installed acceptance calibration (or as written: what a new calibration is fitted on). Any
    other line that is not a row is refused: dropping it would lose a result without a word."""
    rows: dict[tuple, dict] = {}
    for p in sorted((folder / "rows").glob("*.jsonl")):
        text = p.read_text()
        lines = text.splitlines()
        for n, line in enumerate(lines, 1):
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                if n == len(lines) and not text.endswith("\n"):
                    continue  # an interrupted write; the next RowWriter cuts it
                raise UserError(f"{p} line {n}: not JSON (only a torn last line, an interrupted write, is "
                                "ignored); fix or delete that line") from None
            if not _is_row(row):
                raise UserError(f"{p} line {n}: not a bench row (it needs condition, query and matcher); fix or "
                                "delete that line")
            rows[row_key(row)] = judged(row) if judge_rows else row
    return list(rows.values())


def configuration(folder: Path) -> dict:
    """A results folder's config.json: what its rows were made with."""
    if not (folder / "config.json").is_file():
        raise UserError(f"{folder}: no config.json; it is not a `mars-mbl bench accuracy` results folder")
    return read_user_json(folder / "config.json", "bench results configuration (config.json)")


def read_results(folders: list[Path], judge_rows: bool = True) -> list[dict]:
    """The rows of several results folders, each row once: one found in two folders (a folder given twice,
    a merged folder with its shards) counts once, and one found with other results is refused. A row is
    the same when its configuration (config.json without the matchers), its matcher's weights, condition,
    query and matcher are: other experiments, sites or weights share (condition, query, matcher) keys."""
    first: dict[tuple, tuple[dict, Path]] = {}  # key -> (the row as judged now, its folder)
    rows, clashes = [], {}
    for f in map(Path, folders):
        cfg = configuration(f)
        base = json.dumps({k: v for k, v in cfg.items() if k != "matchers"}, sort_keys=True)
        for row in read_rows(f, judge_rows=False):
            now = judged(row)  # a merged copy holds its rows as judged then, its shards as localized
            key = (base, cfg.get("matchers", {}).get(row["matcher"]), *row_key(row))
            if key not in first:
                first[key] = (now, f)
                rows.append(now if judge_rows else row)
            elif _results(first[key][0]) != _results(now):
                pair = (first[key][1], f)
                clashes[pair] = clashes.get(pair, 0) + 1
    if clashes:
        (a, b), more = next(iter(clashes)), len(clashes) - 1
        raise UserError(f"{sum(clashes.values())} rows differ between {a} and {b}"
                        + (f" (and {more} more pairs of folders)" if more else "")
                        + " for the same configuration, condition, query and matcher; refusing to use either: "
                        "keep one folder's rows or rerun them")
    return rows


def _results(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in RUN_FIELDS}


class RowWriter:
    """Appends complete lines to rows/<shard>.jsonl; a torn last line (an interrupted write) is cut first."""

    def __init__(self, folder: Path, shard_label: str):
        self.path = folder / "rows" / f"{shard_label}.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            data = self.path.read_bytes()
            if data and not data.endswith(b"\n"):
                self.path.write_bytes(data[:data.rfind(b"\n") + 1])

    def add(self, row: dict) -> None:
        with open(self.path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
