"""`mars-mbl site` (issue #2): not built yet."""

import typer

from .common import not_built


def register(app: typer.Typer) -> None:
    @app.command("site", help="Not built yet (issue #2).", context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
    def _cmd(ctx: typer.Context):
        not_built("site", 2)
