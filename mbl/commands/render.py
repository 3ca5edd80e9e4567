"""`mars-mbl render` (issue #3): not built yet."""

import typer

from .common import not_built


def register(app: typer.Typer) -> None:
    @app.command("render", help="Not built yet (issue #3).", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
    def _cmd(ctx: typer.Context):
        not_built("render", 3)
