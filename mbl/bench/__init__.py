"""The benchmark: the paper's accuracy experiments (`accuracy`), runtime (`speed`, `render_speed`), tables
and plots, and the method studies (relighting, shape from shading) run as modules.

    from mbl.bench.accuracy import run_accuracy      # mars-mbl bench accuracy
    from mbl.bench.merge import merge_results        # mars-mbl bench merge
    from mbl.bench.speed import run_speed            # mars-mbl bench speed
    from mbl.bench.render_speed import run_render_speed  # mars-mbl bench render
    python -m mbl.bench.relight_eval                 # what each relighting step buys (docs/relight.md)
    python -m mbl.bench.sfs_eval, sfs_stereo_eval    # shape from shading against the truth (docs/sfs.md)
Their committed results live in docs/results/.
"""

from __future__ import annotations
