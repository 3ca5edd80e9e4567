"""Shared CLI plumbing: one-line errors with exit code 2, option parsers, the console."""

from __future__ import annotations

import functools
import math
import sys

import typer
from rich.console import Console
from rich.markup import escape

from martian_cli.errors import UserError
from martian_cli.frames import AzConvention

console = Console(stderr=True, soft_wrap=True)  # messages are never hard-wrapped: a terminal wraps, a log keeps lines
out = Console(soft_wrap=True)


def fail(message: str) -> "typer.Exit":
    """Print a one-line error and return the exit to raise (code 2: bad input)."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)  # [table] stays text
    return typer.Exit(2)


RESUMES = "interrupted; rerun the same command to resume"


def user_errors(fn=None, *, interrupted: str = RESUMES):
    """Turn `UserError` into a one-line message and exit 2, with no traceback; on Ctrl-C print
    `interrupted` (what a rerun does for this command) and exit 130. Use bare or as
    `@user_errors(interrupted="...")`."""
    if fn is None:
        return functools.partial(user_errors, interrupted=interrupted)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except UserError as exc:
            raise fail(str(exc)) from None
        except KeyboardInterrupt:
            console.print(interrupted, highlight=False, soft_wrap=True)
            sys.exit(130)

    return wrapper


def parse_floats(text: str | None, n: int | tuple[int, ...], option: str) -> tuple[float, ...] | None:
    """'A,B[,C]' -> floats, with a one-line error naming the option."""
    if text is None:
        return None
    counts = (n,) if isinstance(n, int) else n
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"{option} {text!r}: expected {' or '.join(map(str, counts))} comma-separated numbers") from None
    if len(vals) not in counts:
        raise UserError(f"{option} {text!r}: expected {' or '.join(map(str, counts))} comma-separated numbers")
    return vals


def az_convention_help(what: str) -> str:
    """The --az-convention help of a command; `what`: which azimuths it converts ("--az is")."""
    return (f"How {what} measured: compass (deg clockwise from north, default) or martian (the paper's: deg "
            "counterclockwise from east).")


def parse_sun(text: str | None, option: str, az_convention: str) -> tuple[float, float] | None:
    """'EL,AZ' in degrees, AZ in `az_convention` -> (EL, compass AZ): the library takes compass only."""
    convention = AzConvention.parse(az_convention)  # refused even when no sun is given
    sun = parse_floats(text, 2, option)
    if sun is None:
        return None
    el, az = sun
    # a non-finite AZ is left for the sun check to name as the user gave it
    return el, convention.to_compass(az) if math.isfinite(az) else az


def parse_size(text: str, option: str, multiple: int = 1) -> tuple[int, int]:
    """'WxH' -> (W, H), each a positive multiple of `multiple`."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"{option} {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 640x480") from None
    if w <= 0 or h <= 0 or w % multiple or h % multiple:
        whole = f"multiples of {multiple}" if multiple > 1 else "numbers"
        raise UserError(f"{option} {text!r}: width and height must be positive {whole} of pixels")
    return w, h


def not_built(name: str, issue: int):
    raise fail(f"`mars-mbl {name}` is not built yet (issue #{issue}); nothing was done")
