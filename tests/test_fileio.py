"""`martian_cli.fileio`: atomic writes that never leave a half file, and never replace what an output
path points at (a symlink is written through, a device or FIFO written into)."""

from __future__ import annotations

import json
import os
import stat
import threading

import pytest

from martian_cli.fileio import atomic_path, write_json


def test_an_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "pose.json"
    write_json(out, {"v": 1})
    with pytest.raises(RuntimeError), atomic_path(out) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert json.loads(out.read_text()) == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pose.json"]


def test_a_symlink_is_written_through_and_kept(tmp_path):
    (tmp_path / "runs").mkdir()
    target = tmp_path / "runs" / "pose-001.json"
    target.write_text("{}")
    link = tmp_path / "latest.json"
    link.symlink_to(target)
    write_json(link, {"status": "ok"})
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert json.loads(target.read_text()) == {"status": "ok"}


def test_a_link_to_a_device_leaves_both_the_link_and_the_device(tmp_path):
    link = tmp_path / "sink.json"
    link.symlink_to(os.devnull)
    write_json(link, {"status": "ok"})
    assert link.is_symlink() and stat.S_ISCHR(os.stat(os.devnull).st_mode)


def test_a_fifo_is_written_into(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    write_json(fifo, {"status": "ok"})
    reader.join(timeout=10)
    assert json.loads(got[0]) == {"status": "ok"} and stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe"]
