"""Shared CLI plumbing: one-line errors with exit code 2, option parsers, the console."""

from __future__ import annotations

import functools
import sys

import typer
from rich.console import Console

from martian_cli.errors import UserError

console = Console(stderr=True)
out = Console()


def fail(message: str) -> "typer.Exit":
    """Print a one-line error and return the exit to raise (code 2: bad input)."""
    console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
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


def parse_size(text: str, option: str, multiple: int = 1) -> tuple[int, int]:
    """'WxH' -> (W, H), each a positive multiple of `multiple`."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"{option} {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 640x480") from None
    if w <= 0 or h <= 0 or w % multiple or h % multiple:
        raise UserError(f"{option} {text!r}: width and height must be positive multiples of {multiple}")
    return w, h


def not_built(name: str, issue: int):
    raise fail(f"`mars-mbl {name}` is not built yet (issue #{issue}); nothing was done")
