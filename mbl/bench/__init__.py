"""The benchmark: the paper's accuracy experiments (`accuracy`), runtime (`speed`, `render_speed`), tables
and plots.

    from mbl.bench.accuracy import run_accuracy      # mars-mbl bench accuracy
    from mbl.bench.merge import merge_results        # mars-mbl bench merge
    from mbl.bench.speed import run_speed            # mars-mbl bench speed
    from mbl.bench.render_speed import run_render_speed  # mars-mbl bench render
"""

from __future__ import annotations


def progress_bar(show: bool = True):
    """A rich progress bar on stderr (disabled when not `show`)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                    console=Console(stderr=True), transient=True, disable=not show)
