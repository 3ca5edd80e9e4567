"""`mars-mbl bench merge`: shards' rows of one experiment into one folder, then its report.

Shards that wrote into one shared folder need only the report; shards run on separate machines are
merged from their copies. Folders of another experiment or configuration are refused, as are
matchers whose weights differ between folders and rows that differ between them; a row found in
several folders (a copy merged twice) is merged once.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path

from .accuracy import describe_difference, open_results
from .experiments import get_experiment
from .report import write_report
from .rows import configuration, read_results, read_rows


def merge_results(folders: list[str | os.PathLike], into: str | os.PathLike | None = None) -> dict:
    """Union the rows of `folders` into `into` (default the first folder) and write its report."""
    folders = [Path(f) for f in folders]
    if not folders:
        raise UserError("name at least one results folder to merge")
    configs = []
    for f in folders:
        if f.exists() and not f.is_dir():
            raise UserError(f"{f}: is a file, not a results folder")
        if not f.is_dir():
            raise UserError(f"{f}: no such folder")
        if not (f / "config.json").exists():
            raise UserError(f"{f}: no config.json; it is not a `mars-mbl bench accuracy` results folder "
                            "(an analysis such as altitude is rebuilt by rerunning its accuracy command)")
        configs.append(configuration(f))
    dest = Path(into) if into is not None else folders[0]
    base = {k: v for k, v in configs[0].items() if k != "matchers"}
    matchers: dict[str, str] = {}
    for f, cfg in zip(folders, configs, strict=True):
        other = {k: v for k, v in cfg.items() if k != "matchers"}
        if other != base:
            raise UserError(f"{f} holds results of another configuration than {folders[0]} "
                            f"({describe_difference(base, other)}); refusing to mix them")
        for name, ident in cfg["matchers"].items():
            if matchers.setdefault(name, ident) != ident:
                raise UserError(f"{f} holds {name} results made with other weights than the other folders; "
                                "refusing to mix them")
    if not read_results(folders):  # also refuses rows that differ between the folders
        raise UserError(f"no rows to merge in {', '.join(map(str, folders))}")
    if (dest / "config.json").is_file() and dest.resolve() not in {f.resolve() for f in folders}:
        read_results([dest, *folders])  # the rows already in `dest` must agree too
    open_results(dest, base, matchers)  # creates dest, or checks it holds this configuration too
    for f in folders:
        if f.resolve() != dest.resolve():
            tag = hashlib.sha256(str(f.resolve()).encode()).hexdigest()[:8]
            with atomic_path(dest / "rows" / f"merged-{f.name}-{tag}.jsonl") as tmp:
                tmp.write_text("".join(json.dumps(r) + "\n" for r in read_rows(f)))
    return write_report(dest, [dest], get_experiment(base["experiment"]))
