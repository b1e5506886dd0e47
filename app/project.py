"""Project folders: the settings, the last result, and the front end's cache, together.

A project folder holds

    linea-project.json   format version, input path, settings (PipelineOptions as JSON)
    result.npz           the last finished `core.pipeline.Result`, as data (`core.io.archive`)
    database.db (+ .linea.json, .colors.npz)   core's feature/match cache (`core.pipeline.cache_path`)

Reopening a project shows the last result without recomputing, and a rerun
reuses the cached features and matches. Before a project is saved, the
session works in a per-input cache folder (`session_folder`), so even an
unsaved session never matches the same images twice.

A project sent by a colleague or downloaded with a paper must be safe to
open, so the result is saved as JSON and plain arrays, never as a pickle:
reading it builds only the dataclasses of `core.pipeline.RESULT_TYPES`.
Projects of format 1 (a pickled result) are not read back: their settings
are, and the user is told to run again. A result saved by another format
version is treated the same way.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from core import __version__
from core.errors import LineaError
from core.io import archive
from core.pipeline import CACHE_FILES, RESULT_TYPES, PipelineOptions, Result, cache_path

from .options_io import options_from_dict, options_to_dict

PROJECT_FILE = "linea-project.json"
RESULT_FILE = "result.npz"
FORMAT_VERSION = 3  # 3: one intrinsics value and one seed in the options
PICKLED_RESULT = "result.pickle"  # format 1, never unpickled
RESULT_MAGIC = "linea-result"


class ProjectError(Exception):
    """A folder that is not a readable Linea project."""


@dataclass
class Project:
    folder: Path
    input_path: Path | None
    options: PipelineOptions
    result: Result | None = None
    warnings: list[str] = field(default_factory=list)
    saved_at: str = ""

    @property
    def cache(self) -> Path:
        return cache_path(self.folder)


def is_project(path: str | Path) -> bool:
    return (Path(path) / PROJECT_FILE).is_file()


def session_folder(input_path: str | Path) -> Path:
    """The working folder (cache) of an unsaved session on `input_path`.

    Under $LINEA_CACHE_DIR, else $XDG_CACHE_HOME/linea, else ~/.cache/linea;
    one subfolder per input (a hash of its absolute path).
    """
    base = os.environ.get("LINEA_CACHE_DIR")
    if not base:
        base = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "linea")
    p = Path(input_path).resolve()
    key = hashlib.sha1(str(p).encode()).hexdigest()[:12]
    return Path(base) / f"{p.name or 'input'}-{key}"


def copy_cache(src_folder: Path, dst_folder: Path) -> None:
    """Copy core's cache files (database and its notes) from one folder to another."""
    dst_folder.mkdir(parents=True, exist_ok=True)
    for name in CACHE_FILES:
        f = Path(src_folder) / name
        if f.is_file() and f.resolve() != (dst_folder / name).resolve():
            shutil.copy2(f, dst_folder / name)


def save_project(folder: str | Path, input_path: str | Path | None, options: PipelineOptions,
                 result: Result | None, cache_from: str | Path | None = None) -> Path:
    """Write (or update) a project folder. Files are replaced atomically, one by one."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ProjectError(f"{folder}: exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    if cache_from is not None and Path(cache_from).resolve() != folder.resolve():
        copy_cache(Path(cache_from), folder)
    meta = {
        "format": FORMAT_VERSION,
        "linea_version": __version__,
        "saved_at": time.strftime("%Y-%m-%d %H:%M:%S"),
        "input": None,
        "settings": options_to_dict(options),
        "result": RESULT_FILE if result is not None else None,
    }
    if input_path is not None:
        p = Path(input_path).resolve()
        try:
            rel = os.path.relpath(p, folder.resolve())
        except ValueError:  # another drive (Windows)
            rel = None
        meta["input"] = {"absolute": str(p), "relative": rel}
    if result is not None:
        header = {"magic": RESULT_MAGIC, "format": FORMAT_VERSION, "linea_version": __version__}
        _atomic_write(folder / RESULT_FILE, lambda f: archive.save(f, result, header))
    else:
        (folder / RESULT_FILE).unlink(missing_ok=True)
    (folder / PICKLED_RESULT).unlink(missing_ok=True)  # an older version's result, now replaced
    _atomic_write(folder / PROJECT_FILE, lambda f: f.write(json.dumps(meta, indent=2).encode()))
    return folder


def load_project(folder: str | Path) -> Project:
    """Read a project folder; problems that still leave the settings usable become warnings."""
    folder = Path(folder)
    meta_path = folder / PROJECT_FILE
    if not meta_path.is_file():
        raise ProjectError(f"{folder}: not a Linea project (no {PROJECT_FILE})")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise ProjectError(f"{meta_path}: unreadable project file ({e})") from None
    if not isinstance(meta, dict) or type(meta.get("format")) is not int:
        raise ProjectError(f"{meta_path}: not a Linea project file")
    warnings: list[str] = []
    if meta["format"] > FORMAT_VERSION:
        warnings.append(f"this project was saved by a newer Linea ({meta.get('linea_version')}); "
                        "some settings may be ignored")
    unknown: list[str] = []
    try:
        options = options_from_dict(meta.get("settings") or {}, unknown=unknown)
    except (TypeError, ValueError, LineaError) as e:
        raise ProjectError(f"{meta_path}: unreadable settings ({e})") from None
    if unknown:
        warnings.append("settings this version does not know were ignored: " + ", ".join(unknown))
    input_path = _resolve_input(folder, meta.get("input"))
    if meta.get("input") and input_path is None:
        warnings.append(f"the project's input {meta['input'].get('absolute')} no longer exists")
    result = None
    if meta.get("result"):
        result, why = _load_result(folder / Path(str(meta["result"])).name)
        if why:
            warnings.append(why)
    return Project(folder, input_path, options, result, warnings, meta.get("saved_at", ""))


def _resolve_input(folder: Path, entry) -> Path | None:
    if not entry:
        return None
    rel = entry.get("relative")
    if rel:
        p = (folder / rel).resolve()
        if p.exists():
            return p
    p = Path(entry.get("absolute", ""))
    return p if entry.get("absolute") and p.exists() else None


def _load_result(path: Path) -> tuple[Result | None, str]:
    if path.name == PICKLED_RESULT:
        return None, ("the saved result is a pickle from an older Linea, which is not opened because a pickle "
                      "can run code; the settings were kept: run again to recompute it")
    if not path.is_file():
        return None, f"the saved result {path.name} is missing; run again to recompute it"
    try:
        with open(path, "rb") as f:
            header, result = archive.load(f, RESULT_TYPES)
    except archive.ArchiveError as e:
        return None, f"the saved result could not be read ({e}); run again to recompute it"
    if header.get("magic") != RESULT_MAGIC or not isinstance(result, Result):
        return None, "the saved result is not a Linea result; run again to recompute it"
    if header.get("format") != FORMAT_VERSION:
        return None, (f"the saved result has format {header.get('format')} (this Linea reads {FORMAT_VERSION}); "
                      "run again to recompute it")
    return result, ""


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
