"""`mars-mbl train` (issue #5): not built yet."""

import typer

from .common import not_built


def register(app: typer.Typer) -> None:
    @app.command("train", help="Not built yet (issue #5).", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
    def _cmd(ctx: typer.Context):
        not_built("train", 5)
