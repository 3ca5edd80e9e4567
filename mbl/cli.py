"""The `mars-mbl` command line: one typer app, one module per subcommand under `mbl.commands`."""

from __future__ import annotations

import sys

import typer

app = typer.Typer(
    name="mars-mbl",
    help="Map-based localization for Mars rotorcraft: render sites, make training triplets, train "
         "Geo-LoFTR, localize images against HiRISE-like maps, benchmark. Sun azimuths are compass "
         "degrees (clockwise from north) unless an option says otherwise.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


from .commands import bench, fly, localize, make_triplets, relight, render, sfs, site, sun, train  # noqa: E402

for _module in (site, sun, render, make_triplets, train, localize, relight, sfs, bench, fly):
    _module.register(app)



def main() -> None:
    """The `mars-mbl` entry point: the app, with a usage error (an unknown option, a value of the wrong
    type, a missing argument) printed as one `error:` line and exit 2, like every other bad input,
    instead of Typer's box."""
    try:
        code = app(prog_name="mars-mbl", standalone_mode=False)
    except typer.TyperException as exc:  # Typer's usage errors
        message = exc.format_message()
        if "\n" in message:  # no arguments at all: the help
            exc.show()
        else:
            ctx = getattr(exc, "ctx", None)
            typer.echo(f"error: {message}" + (f" (see `{ctx.command_path} --help`)" if ctx is not None else ""), err=True)
        sys.exit(getattr(exc, "exit_code", 2))
    except typer.Abort:  # Ctrl-C while Typer parses, before a command's own handling
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
