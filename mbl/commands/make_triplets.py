"""`mars-mbl make-triplets` (issue #4): not built yet."""

import typer

from .common import not_built


def register(app: typer.Typer) -> None:
    @app.command("make-triplets", help="Not built yet (issue #4).", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
    def _cmd(ctx: typer.Context):
        not_built("make-triplets", 4)
