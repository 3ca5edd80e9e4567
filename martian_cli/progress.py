"""The one progress bar of every long job (renders, triplets, training, localization, benchmarks)."""

from __future__ import annotations

import sys
import time

LOG_EVERY_S = 30.0  # where stderr is not a terminal: a progress line at most this often


def progress_bar(show: bool = True, *fields: str, transient: bool = True):
    """A rich progress bar on stderr: description, bar, done/total, elapsed, ETA, then one
    `name value` column per task field in `fields` (e.g. a training loss). Disabled unless `show`.
    Where stderr is not a terminal (a log file, a batch job) a bar cannot redraw: `LineProgress` writes
    a line instead."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    if show and not console.is_terminal:
        return LineProgress(fields)
    extra = [TextColumn(f"{name} {{task.fields[{name}]}}") for name in fields]
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), *extra,
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                    console=console, transient=transient, disable=not show)


class LineProgress:
    """The progress bar's stand-in for a log: `description: done/total (pct), elapsed, ETA [, field value]`
    on stderr every LOG_EVERY_S seconds, and once more when a task that printed finishes (a short task
    prints nothing, as a transient bar leaves nothing)."""

    def __init__(self, fields: tuple[str, ...] = ()):
        self.fields = fields
        self.tasks: list[dict] = []

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        for i, t in enumerate(self.tasks):
            if t["printed"] and not t["final"]:
                self._line(i)

    def add_task(self, description: str, total: float | None = None, completed: float = 0, **fields) -> int:
        now = time.monotonic()
        self.tasks.append({"description": description, "total": total, "completed": completed, "start": now,
                           "start_done": completed, "last": now, "printed": False, "final": False, **fields})
        return len(self.tasks) - 1

    def advance(self, task: int, advance: float = 1) -> None:
        self.update(task, advance=advance)

    def update(self, task: int, advance: float | None = None, completed: float | None = None,
               description: str | None = None, total: float | None = None, **fields) -> None:
        t = self.tasks[task]
        if completed is not None:
            t["completed"] = completed
        if advance:
            t["completed"] += advance
        if description is not None:
            t["description"] = description
        if total is not None:
            t["total"] = total
        t.update(fields)
        finished = t["total"] is not None and t["completed"] >= t["total"]
        if (finished and t["printed"]) or time.monotonic() - t["last"] >= LOG_EVERY_S:
            self._line(task, finished)

    def _line(self, task: int, finished: bool = False) -> None:
        t = self.tasks[task]
        now = time.monotonic()
        elapsed = now - t["start"]
        done, total = t["completed"], t["total"]
        parts = [f"{t['description']}: {_num(done)}" + ("" if total is None else
                                                         f"/{_num(total)} ({100 * done / max(total, 1e-9):.0f}%)"),
                 f"{_hms(elapsed)} elapsed"]
        rate = (done - t["start_done"]) / elapsed if elapsed > 0 else 0.0
        if total is not None and rate > 0 and done < total:
            parts.append(f"ETA {_hms((total - done) / rate)}")
        parts += [f"{name} {t[name]}" for name in self.fields if name in t]
        print(", ".join(parts), file=sys.stderr, flush=True)
        t.update(last=now, printed=True, final=finished)


def _num(v: float) -> str:
    """A count as a whole number (4194304, not 4.1943e+06), a fraction with 3 digits."""
    return f"{int(v)}" if float(v).is_integer() else f"{v:.3g}"


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
