"""`mbl.bench.rows` and `mars-mbl bench merge`: reading rows files, rows found in several folders, and the
folders merge refuses (found by probing). The results folder is a real one, docs/results/session10/sun-el-disk
(32 rows), copied."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from martian_cli.errors import UserError
from mbl.bench.rows import read_results, read_rows
from mbl.cli import app

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "session10" / "sun-el-disk"
runner = CliRunner()


def _copy(tmp_path, name, edit=None):
    """A copy of RESULTS; `edit(rows)`: what its rows file holds instead (a list of lines or rows)."""
    shutil.copytree(RESULTS, tmp_path / name, ignore=shutil.ignore_patterns("*.png", "*.csv", "*.md"))
    if edit is not None:
        path = tmp_path / name / "rows" / "0-of-1.jsonl"
        lines = edit([json.loads(x) for x in path.read_text().splitlines()])
        path.write_text("".join((x if isinstance(x, str) else json.dumps(x)) + "\n" for x in lines))
    return tmp_path / name


def _refused(args, says):
    r = runner.invoke(app, ["bench", *args])
    assert r.exit_code == 2 and says in r.output and "Traceback" not in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_lines_that_are_not_rows_are_refused_with_their_file_and_line(tmp_path):
    """A line that is not JSON was dropped silently even mid-file, and JSON that is not a row gave a KeyError;
    only a torn last line (an interrupted write) is ignored."""
    for bad in ("not json", '{"a": 1}', "[1, 2]", ""):
        folder = _copy(tmp_path, f"bad{len(list(tmp_path.iterdir()))}", lambda rows, bad=bad: [*rows[:3], bad, *rows[3:]])
        with pytest.raises(UserError, match=r"0-of-1.jsonl line 4: not (JSON|a bench row)"):
            read_rows(folder)
        _refused(["merge", str(folder)], f"{folder}/rows/0-of-1.jsonl line 4:")
        _refused(["accept", str(folder), "--out", str(tmp_path / "acc")], "line 4:")
        assert not (tmp_path / "acc").exists() and not (folder / "errors.csv").exists()
    torn = _copy(tmp_path, "torn")
    with open(torn / "rows" / "0-of-1.jsonl", "a") as fh:
        fh.write('{"condition": "el2", "que')
    assert len(read_rows(torn)) == 32
    whole = _copy(tmp_path, "whole", lambda rows: [*rows, '{"condition": "el2", "que'])  # it ends in a newline
    with pytest.raises(UserError, match="line 33: not JSON"):
        read_rows(whole)


def test_a_row_in_several_folders_is_read_once_and_rows_that_differ_are_refused(tmp_path):
    a, b = _copy(tmp_path, "a"), _copy(tmp_path, "b", lambda rows: [{**r, "runtime_s": 1.0} for r in rows])
    assert len(read_results([a, a, b])) == 32  # the timing is how a run went, not what it found
    other = _copy(tmp_path, "other", lambda rows: [{**r, "ev_inlier_ratio": 0.01} for r in rows[:5]])
    with pytest.raises(UserError, match=f"^5 rows differ between {a} and {other} for the same configuration"):
        read_results([a, other])
    cfg = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "experiment": "sun-az"}))
    assert len(read_results([a, other])) == 37  # another experiment's rows, under the same keys


def test_merge_takes_a_row_in_several_folders_once_and_refuses_rows_that_differ(tmp_path):
    """Found by probing: two folders that disagree on 40 rows merged as `40 of 40 rows`, the first kept."""
    a, b = _copy(tmp_path, "a"), _copy(tmp_path, "b")
    r = runner.invoke(app, ["bench", "merge", str(a), str(b), "--into", str(tmp_path / "m")])
    assert r.exit_code == 0 and "(32 of 32 rows)" in r.output, r.output
    conf = _copy(tmp_path, "conf", lambda rows: [{**r, "error_m": 99.0, "pose_error_m": 99.0} for r in rows])
    _refused(["merge", str(a), str(conf), "--into", str(tmp_path / "m2")], f"32 rows differ between {a} and {conf}")
    assert not (tmp_path / "m2").exists()
    before = sorted(p.name for p in (tmp_path / "m" / "rows").iterdir())
    _refused(["merge", str(conf), "--into", str(tmp_path / "m")], f"32 rows differ between {tmp_path / 'm'} and {conf}")
    assert sorted(p.name for p in (tmp_path / "m" / "rows").iterdir()) == before


def test_merge_refuses_files_and_folders_without_rows(tmp_path):
    a = _copy(tmp_path, "a")
    _refused(["merge", str(a / "config.json")], f"{a / 'config.json'}: is a file, not a results folder")
    _refused(["merge", str(a), "--into", str(a / "config.json")], f"--into {a / 'config.json'}: is a file; give a folder")
    (tmp_path / "norows").mkdir()
    shutil.copy(a / "config.json", tmp_path / "norows")
    _refused(["merge", str(tmp_path / "norows")], f"no rows to merge in {tmp_path / 'norows'}")
    assert sorted(p.name for p in (tmp_path / "norows").iterdir()) == ["config.json"]
