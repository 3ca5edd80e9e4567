"""`martian_cli.progress`: a bar on a terminal; in a log (stderr not a terminal) a line every
LOG_EVERY_S seconds and one when a task that printed finishes."""

from __future__ import annotations

from martian_cli import progress
from martian_cli.progress import LineProgress, progress_bar


def test_a_log_gets_lines_with_done_total_and_fields(monkeypatch, capsys):
    monkeypatch.setattr(progress, "LOG_EVERY_S", 0.0)
    with progress_bar(True, "loss") as bar:
        assert isinstance(bar, LineProgress)  # pytest's stderr is not a terminal
        task = bar.add_task("train", total=4, loss="-")
        for k in range(4):
            bar.update(task, advance=1, loss=f"{1.0 / (k + 1):.2f}")
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0].startswith("train: 1/4 (25%)") and "elapsed" in lines[0] and "loss 1.00" in lines[0]
    assert lines[-1].startswith("train: 4/4 (100%)") and "loss 0.25" in lines[-1] and "ETA" not in lines[-1]
    assert len(lines) == 4


def test_a_short_task_in_a_log_prints_nothing(capsys):
    with progress_bar(True) as bar:
        task = bar.add_task("matching", total=9)
        for _ in range(9):
            bar.advance(task)
    assert capsys.readouterr().err == ""


def test_a_disabled_bar_prints_nothing_anywhere(monkeypatch, capsys):
    monkeypatch.setattr(progress, "LOG_EVERY_S", 0.0)
    with progress_bar(False) as bar:
        bar.advance(bar.add_task("x", total=2), 2)
    assert capsys.readouterr().err == ""
