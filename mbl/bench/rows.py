"""Bench rows: one JSON line per (condition, query, matcher) under `<experiment>/rows/K-of-N.jsonl`, the
columns of errors.csv, and reading them back judged by the installed acceptance calibration. Written by
`accuracy`, read by `report`, `merge` and `accept`."""

from __future__ import annotations

import json
import os
from pathlib import Path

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


def read_rows(folder: Path, judge_rows: bool = True) -> list[dict]:
    """All complete rows of a results folder (every shard's file; a torn last line is ignored), judged
    by the installed acceptance calibration (or as written: what a new calibration is fitted on)."""
    rows: dict[tuple, dict] = {}
    for p in sorted((folder / "rows").glob("*.jsonl")):
        for line in p.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            rows[row_key(row)] = judged(row) if judge_rows else row
    return list(rows.values())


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
