"""Dataclass trees saved as data: a JSON outline and an .npz of arrays, read back without pickle.

A saved result must be safe to open when it comes from a stranger, so the
file holds nothing that can run code: `numpy.load(..., allow_pickle=False)`
refuses object arrays, and the outline can only name dataclasses the reader
lists in `types`, which are built from their fields and nothing else.

Outline nodes: JSON null, booleans, numbers and strings stand for themselves,
JSON lists for lists; everything else is an object tagged by "$":
  array (a key into the .npz), arrays (a list of arrays packed into one, with
  offsets), scalar (a numpy scalar and its dtype), tuple, dict (its items, so
  keys keep their type), path, and dataclass (a listed type's name and fields).
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np

from ..errors import LineaError

OUTLINE = "outline"
PLAIN = (bool, int, float, str, type(None))


class ArchiveError(Exception):
    """A file that is not an archive this reader can turn into the listed types."""


def save(file, obj, header: dict) -> None:
    """Write `obj` (dataclasses, containers, arrays, numbers, strings, paths) to `file`, an .npz."""
    arrays: dict[str, np.ndarray] = {}

    def array(a: np.ndarray) -> str:
        if a.dtype.hasobject:
            raise ArchiveError(f"cannot save an array of Python objects ({a.dtype})")
        key = f"a{len(arrays)}"
        arrays[key] = a
        return key

    def node(x):
        t = type(x)
        if t in PLAIN:
            return x
        if isinstance(x, np.ndarray):
            return {"$": "array", "key": array(x)}
        if isinstance(x, np.generic):
            return {"$": "scalar", "dtype": x.dtype.str, "v": x.item()}
        if t is list:
            if _packable(x):
                lengths = np.array([len(a) for a in x], dtype=np.int64)
                return {"$": "arrays", "key": array(np.concatenate(x)), "lengths": array(lengths)}
            return [node(v) for v in x]
        if t is tuple:
            return {"$": "tuple", "v": [node(v) for v in x]}
        if t is dict:
            return {"$": "dict", "v": [[node(k), node(v)] for k, v in x.items()]}
        if isinstance(x, Path):
            return {"$": "path", "v": str(x)}
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return {"$": "dataclass", "type": t.__qualname__,
                    "v": {f.name: node(getattr(x, f.name)) for f in dataclasses.fields(x)}}
        raise ArchiveError(f"cannot save a value of type {t.__module__}.{t.__qualname__}")

    outline = dict(header, root=node(obj))
    np.savez(file, **{OUTLINE: np.array(json.dumps(outline))}, **arrays)


def load(file, types: tuple[type, ...]) -> tuple[dict, object]:
    """Read an archive written by `save`: (its header, the object). Only `types` may appear in it."""
    by_name = {t.__qualname__: t for t in types}
    try:
        z = np.load(file, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an .npz")
        with z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:  # truncated, a pickle, an object array
        raise ArchiveError(f"not a readable archive ({e})") from None
    try:
        outline = json.loads(str(arrays.pop(OUTLINE)[()]))
    except (KeyError, ValueError) as e:
        raise ArchiveError(f"the archive has no readable outline ({e})") from None

    def array(key) -> np.ndarray:
        if key not in arrays:
            raise ArchiveError(f"the outline names a missing array {key!r}")
        return arrays[key]

    def value(n):
        if type(n) in PLAIN:
            return n
        if type(n) is list:
            return [value(v) for v in n]
        if type(n) is not dict:
            raise ArchiveError(f"unexpected outline node {n!r:.60}")
        tag = n.get("$")
        if tag == "array":
            return array(n["key"])
        if tag == "arrays":
            data, lengths = array(n["key"]), array(n["lengths"])
            return np.split(data, np.cumsum(lengths)[:-1])
        if tag == "scalar":
            return np.dtype(n["dtype"]).type(n["v"])
        if tag == "tuple":
            return tuple(value(v) for v in n["v"])
        if tag == "dict":
            return {value(k): value(v) for k, v in n["v"]}
        if tag == "path":
            return Path(n["v"])
        if tag == "dataclass":
            return _dataclass(by_name, n["type"], {k: value(v) for k, v in n["v"].items()})
        raise ArchiveError(f"unknown outline tag {tag!r}")

    try:
        root = value(outline.pop("root"))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ArchiveError(f"malformed outline ({type(e).__name__}: {e})") from None
    return outline, root


def _packable(x: list) -> bool:
    """A non-empty list of arrays of one dtype and one row shape: stored as one array and its lengths."""
    if not x or not all(type(a) is np.ndarray and a.ndim >= 1 for a in x):
        return False
    return len({(a.dtype.str, a.shape[1:]) for a in x}) == 1


def _dataclass(by_name: dict, name: str, values: dict):
    cls = by_name.get(name)
    if cls is None:
        raise ArchiveError(f"the archive holds a {name!r}, which this reader does not accept")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(fields)
    if unknown:
        raise ArchiveError(f"{name} has no field(s) {', '.join(sorted(unknown))}: saved by another version")
    try:
        obj = cls(**{k: v for k, v in values.items() if fields[k].init})
    except (TypeError, ValueError, LineaError) as e:  # a required field missing, a value its checks refuse
        raise ArchiveError(f"{name} cannot be rebuilt ({e}): saved by another version") from None
    for k, v in values.items():
        if not fields[k].init:
            object.__setattr__(obj, k, v)
    return obj
