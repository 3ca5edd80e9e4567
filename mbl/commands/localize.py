"""`mars-mbl localize` (issue #6): not built yet."""

import typer

from .common import not_built


def register(app: typer.Typer) -> None:
    @app.command("localize", help="Not built yet (issue #6).", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
    def _cmd(ctx: typer.Context):
        not_built("localize", 6)
