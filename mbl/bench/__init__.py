"""The benchmark: the paper's accuracy experiments (`accuracy`), runtime (`speed`, `render_speed`), tables
and plots.

    from mbl.bench.accuracy import run_accuracy      # mars-mbl bench accuracy
    from mbl.bench.merge import merge_results        # mars-mbl bench merge
    from mbl.bench.speed import run_speed            # mars-mbl bench speed
    from mbl.bench.render_speed import run_render_speed  # mars-mbl bench render
"""

from __future__ import annotations
