"""Atomic writes and dataset manifests: an interrupted run never leaves a half file that looks whole."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import stat
import tempfile
from pathlib import Path

from .layout import MAPS, QUERIES, SITE_FILES, SITE_JSON, companions_of, map_files, query_files


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds.

    A symlink is written through (its target replaced, the link kept); a device, FIFO or socket
    (`--out /dev/stdout`) is written into, never replaced by a file.
    """
    path = Path(path)
    if _is_stream(path):
        fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.stem}-", suffix=path.suffix)
        os.close(fd)
        try:
            yield Path(tmp)
            with open(tmp, "rb") as src, open(path, "wb") as dst:
                shutil.copyfileobj(src, dst)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        return
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.stem}-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; finished files get normal permissions
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _is_stream(path: Path) -> bool:
    """An existing device, FIFO or socket (through any symlinks): written into, not replaced."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def check_file(path: str | os.PathLike, what: str = "a file") -> Path:
    """An existing file, or a one-line UserError saying what is there instead."""
    from .errors import UserError

    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such file")
    if path.is_dir():
        raise UserError(f"{path}: is a folder, expected {what}")
    return path


def read_json(path: str | os.PathLike):
    return json.loads(Path(path).read_text())


def read_user_json(path: str | os.PathLike, what: str):
    """A JSON file a user named (`what`: e.g. "--plan" or "camera JSON"), or a one-line UserError."""
    from .errors import UserError

    path = check_file(path, what)
    try:
        return read_json(path)
    except (ValueError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not valid JSON ({exc}); pass a {what}") from None


class Manifest:
    """What is complete in a dataset folder, safe for N shards writing into one folder.

    Each shard records its items in `manifest.d/<shard>.json`; `manifest.json` is the merge of all
    shard files, rewritten atomically after each update, so readers only ever see complete entries.
    """

    def __init__(self, folder: str | os.PathLike, shard: str = "all", meta: dict | None = None):
        self.folder = Path(folder)
        self.shard = shard.replace("/", "-of-")
        self.meta = meta or {}
        self._own_path = self.folder / "manifest.d" / f"{self.shard}.json"
        self.items: dict[str, dict] = {}
        if self._own_path.exists():
            self.items = read_json(self._own_path).get("items", {})
        # entries whose files were found whole (checked once per process; what this process adds is whole)
        self._whole: dict[str, dict] = {}

    def done(self, key: str) -> bool:
        return key in self.items and self._is_whole(key, self.items[key])

    def add(self, key: str, entry: dict) -> None:
        self.items[key] = entry
        self._whole[key] = entry
        write_json(self._own_path, {"meta": self.meta, "items": self.items})
        self.merge()

    def _is_whole(self, key: str, entry: dict) -> bool:
        """Every file an entry lists exists and reads as complete (see `file_is_whole`): a resume must
        not count a truncated image or a deleted depth file as done."""
        if self._whole.get(key) == entry:
            return True
        files = entry.get("files") if isinstance(entry, dict) else None
        if files is None and isinstance(entry, dict) and "file" in entry:
            files = [entry["file"]]
        if not all(file_is_whole(self.folder / f) for f in files or []):
            return False
        self._whole[key] = entry
        return True

    def merge(self) -> dict:
        """Merge the shards' files into manifest.json, leaving out entries whose files are missing or
        damaged (so that a rerun makes them again)."""
        merged: dict[str, dict] = {}
        meta: dict = {}
        for p in sorted((self.folder / "manifest.d").glob("*.json")):
            d = read_json(p)
            meta.update(d.get("meta", {}))
            merged.update({k: e for k, e in d.get("items", {}).items() if self._is_whole(k, e)})
        out = {"meta": meta, "count": len(merged), "items": dict(sorted(merged.items()))}
        write_json(self.folder / "manifest.json", out)
        return out


PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def file_is_whole(path: str | os.PathLike) -> bool:
    """A cheap completeness check of a written file: it exists, is not empty and, by its type, ends as it
    should (PNG: the IEND chunk; NPZ: a readable zip directory with readable members; JSON: parses;
    TIFF: every strip or tile lies inside the file)."""
    path = Path(path)
    try:
        if not path.is_file() or path.stat().st_size == 0:
            return False
        suffix = path.suffix.lower()
        if suffix == ".png":
            with open(path, "rb") as fh:
                fh.seek(-len(PNG_END), os.SEEK_END)
                return fh.read() == PNG_END
        if suffix == ".npz":
            import zipfile

            with zipfile.ZipFile(path) as zf:
                return all(info.header_offset + info.compress_size <= path.stat().st_size for info in zf.infolist())
        if suffix == ".json":
            read_json(path)
            return True
        if suffix in (".tif", ".tiff"):
            import tifffile

            size = path.stat().st_size
            with tifffile.TiffFile(path) as tif:
                page = tif.pages[0]
                return all(o + n <= size for o, n in zip(page.dataoffsets, page.databytecounts, strict=True))
    except Exception:  # noqa: BLE001 - any failure to read it back means it is not whole
        return False
    return True


def parse_shard(text: str | None) -> tuple[int, int]:
    """'K/N' (0-based K) or 'auto' (SLURM array / Kubernetes indexed Job) -> (K, N)."""
    from .errors import UserError

    if text is None or text == "":
        return 0, 1
    if text == "auto":
        env = os.environ

        def number(name: str, default: str | None = None) -> int:
            value = env.get(name, default)
            try:
                return int(value)
            except (TypeError, ValueError):
                raise UserError(f"--shard auto: {name}={value!r} is not an integer; fix it or pass --shard K/N") from None

        if "SLURM_ARRAY_TASK_ID" in env:
            k = number("SLURM_ARRAY_TASK_ID") - number("SLURM_ARRAY_TASK_MIN", "0")
            count = "SLURM_ARRAY_TASK_COUNT"
            index = "SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN"
        elif "JOB_COMPLETION_INDEX" in env:
            k = number("JOB_COMPLETION_INDEX")
            count = next((c for c in ("MARS_MBL_SHARDS", "JOB_COMPLETIONS") if c in env), "MARS_MBL_SHARDS")
            index = "JOB_COMPLETION_INDEX"
        else:
            raise UserError("--shard auto found neither SLURM_ARRAY_TASK_ID nor JOB_COMPLETION_INDEX; pass --shard K/N")
        if count not in env:
            if k == 0:
                return 0, 1
            raise UserError(f"--shard auto: {index} is {k} but {count} (the number of shards) is not set; set it, "
                            "or pass --shard K/N")
        n = number(count)
        if n < 1 or not 0 <= k < n:
            raise UserError(f"--shard auto: {index} is {k} and {count} is {n}: need 0 <= index < count; fix the "
                            "job's array, or pass --shard K/N")
        return k, n
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise UserError(f"--shard {text!r} is not K/N (e.g. 0/4)") from None
    if n < 1 or not 0 <= k < n:
        raise UserError(f"--shard {text!r}: need 0 <= K < N")
    return k, n


def check_writable(path: str | os.PathLike, option: str, folder: bool = False) -> Path:
    """Fail before any work when `path` (a file, or a folder when `folder`) cannot be written."""
    from .errors import UserError

    path = Path(path)
    if path.is_dir() and not folder:
        raise UserError(f"{option} {path}: is a folder; give a file name inside it")
    if folder and path.exists() and not path.is_dir():
        raise UserError(f"{option} {path}: is a file; give a folder")
    base = path if folder else path.parent
    base = base if str(base) else Path(".")
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise UserError(f"{option} {path}: {base} is a file, not a folder; give another path")
    if not os.access(base, os.W_OK | os.X_OK):
        raise UserError(f"{option} {path}: cannot write in {base} (permission denied); give a writable folder")
    return path


def check_tif_path(path: str | os.PathLike, option: str, what: str) -> Path:
    """An output path for a GeoTIFF (.tif or .tiff), or a one-line UserError: a GeoTIFF under another
    name (a query's .png) would be read as what that name says."""
    from .errors import UserError

    path = Path(path)
    if path.suffix.lower() not in (".tif", ".tiff"):
        raise UserError(f"{option} {path}: give a .tif path for {what}")
    return path


def check_outputs(outputs: dict, inputs) -> None:
    """Refuse output paths that would overwrite an input of the same command or a file named from it (its
    sidecar; a map's depth and truth depth, which readers take as that map's by name), or an existing file
    of a site or render folder, whoever's input it is (`kept_by_a_folder`).

    outputs: option label -> path (None: not written); inputs: paths (None skipped). Paths are compared
    resolved, so `./a.tif`, `a.tif` and a symlink to it are the same file.
    """
    from .errors import UserError

    protected: dict[Path, str] = {}
    for p in inputs:
        if p is None:
            continue
        p = Path(p)
        for companion, what in companions_of(p).items():
            protected.setdefault(companion.resolve(), f"{what} of the input {p}")
        protected[p.resolve()] = f"the input {p}"
    seen: dict[Path, str] = {}
    for option, p in outputs.items():
        if p is None:
            continue
        r = Path(p).resolve()
        what = protected.get(r) or kept_by_a_folder(p)
        if what:
            raise UserError(f"{option} {p}: is {what}; writing there would overwrite it, give another path")
        if r in seen:
            raise UserError(f"{option} {p}: {seen[r]} writes there too; give two different paths")
        seen[r] = option


_SITE_LAYERS = {"dtm": "the DTM", "ortho": "the ortho", "truth_surface": "the true surface",
                "truth_albedo": "the true albedo"}


def kept_by_a_folder(path: str | os.PathLike) -> str | None:
    """What the existing file `path` is to a site or render folder ("the true surface of the site in
    s7/ (site.json)"), or None: not an existing file, or no such folder's.

    A site's file is one its site.json lists, site.json sitting in the file's folder or one or two up (a
    site.json that does not read still marks a site: its files under the standard names count); a
    render's is a map or query image or a file named from it whose sidecar says it was rendered. Both are
    looked for around the path as given (the message names the folders so) and around its target.
    """
    path = Path(path)
    if not path.is_file():
        return None
    real = path.resolve()
    return _site_owner(real, [path, real]) or _render_owner(real, [path, real])


def _site_owner(real: Path, places: list[Path]) -> str | None:
    read: set[Path] = set()
    for place in places:
        for folder in list(place.parents)[:3]:
            site_json = folder / SITE_JSON
            if not site_json.is_file() or site_json.resolve() in read:
                continue
            read.add(site_json.resolve())
            if site_json.resolve() == real:
                return f"the description of the site in {folder}/"
            for layer, rel in _site_files(site_json).items():
                if (folder / rel).resolve() == real:
                    what = _SITE_LAYERS.get(layer, f"the {layer} file")
                    return f"{what} of the site in {folder}/ ({SITE_JSON})"
    return None


def _site_files(site_json: Path) -> dict[str, str]:
    """Layer -> path in the folder, as site.json lists them; the standard names if it does not read."""
    try:
        return {layer: str(entry["path"]) for layer, entry in read_json(site_json)["files"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {layer: rel for layer, (rel, _) in SITE_FILES.items()}


def _render_owner(real: Path, places: list[Path]) -> str | None:
    for place in places:
        folder = place.parent
        if folder.name == MAPS:
            files_of, kind, image_is = map_files, "map", "the map image"
        elif folder.name == QUERIES:
            files_of, kind, image_is = query_files, "observation", "the query image"
        else:
            continue
        render = folder.parent
        # the item's name is the file's stem, less what a companion's name adds after an underscore
        parts = place.stem.split("_")
        for n in range(len(parts), 0, -1):
            files = files_of(render, "_".join(parts[:n]))
            owned = {files.image: image_is, **companions_of(files.image)}
            hit = next((p for p in owned if p.resolve() == real), None)
            if hit is None or _kind(files.sidecar) != kind:
                continue
            where = f"{files.image.relative_to(render)} of the render in {render}/"
            return f"{image_is} {where}" if hit == files.image else f"{owned[hit]} of {where}"
    return None


def _kind(sidecar: Path) -> str | None:
    """A sidecar's "kind" (what wrote the image: "map", "observation"), None if it has none or does not read:
    one small file, where the render's manifest may list a million queries."""
    try:
        meta = read_json(sidecar)
    except (OSError, ValueError):
        return None
    return meta.get("kind") if isinstance(meta, dict) else None
