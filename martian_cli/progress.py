"""The one progress bar of every long job (renders, triplets, training, localization, benchmarks)."""

from __future__ import annotations


def progress_bar(show: bool = True, *fields: str, transient: bool = True):
    """A rich progress bar on stderr: description, bar, done/total, elapsed, ETA, then one
    `name value` column per task field in `fields` (e.g. a training loss). Disabled unless `show`."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    extra = [TextColumn(f"{name} {{task.fields[{name}]}}") for name in fields]
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), *extra,
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                    console=Console(stderr=True), transient=transient, disable=not show)
