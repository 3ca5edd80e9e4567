"""The command line the triplet studies share (`python -m mbl.bench.depth_use`, `relief_signal`): a triplets
folder, its split, how many pairs, a JSON out; a UserError is one line and exit 2."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from martian_cli.errors import UserError


def study_parser(doc: str, checkpoint_help: str | None = None) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    if checkpoint_help:
        ap.add_argument("checkpoint", type=Path, help=checkpoint_help)
    ap.add_argument("--triplets", type=Path, required=True, help="a triplets folder (relit, for a relit model)")
    ap.add_argument("--split", default="val", help="val (held out by query), train or all")
    ap.add_argument("--max-pairs", type=int, default=48, help="at most this many triplets, spread over the split")
    ap.add_argument("--out", type=Path, help="write the result as JSON here")
    return ap


def run_study(study, *args):
    """`study(*args)`, or exit 2 with its UserError on one line."""
    try:
        return study(*args)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
