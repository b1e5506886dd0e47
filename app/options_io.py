"""PipelineOptions <-> plain JSON dicts, for project files and the command line of the GUI.

The options are nested frozen dataclasses owned by `core`. A project saved by
an older or newer Linea may lack keys or carry unknown ones: missing keys keep
core's defaults and unknown keys are reported, so a project never fails to
open because an option was added or renamed.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from core.pipeline import Intrinsics, PipelineOptions


def options_to_dict(options: Any) -> dict:
    """A JSON-safe dict of a (nested) options dataclass."""
    out = {}
    for f in dataclasses.fields(options):
        v = getattr(options, f.name)
        if dataclasses.is_dataclass(v):
            v = options_to_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


# settings that earlier versions saved and that no longer exist, read without a warning
# never read: the method and the seed are PipelineOptions.method and .seed
RETIRED = {"solver.method", "solver.seed"}


def _one_intrinsics(data: dict) -> dict:
    """Settings saved before the intrinsics were one value carried three exclusive keys."""
    old = {k: data[k] for k in ("calibration", "focal", "uncalibrated") if k in data}
    if not old:
        return data
    data = {k: v for k, v in data.items() if k not in old}
    if "intrinsics" not in data:
        i = Intrinsics.from_flags(old.get("calibration"), old.get("focal"), bool(old.get("uncalibrated")))
        data["intrinsics"] = options_to_dict(i)
    return data


def options_from_dict(data: dict, cls=PipelineOptions, unknown: list[str] | None = None, prefix: str = ""):
    """Rebuild `cls` from `data`; keys `cls` does not know are appended to `unknown`.

    Raises ValueError or `core.errors.InputError` on a value the options refuse.
    """
    if cls is PipelineOptions:
        data = _one_intrinsics(data or {})
    default = cls()
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in (data or {}).items():
        if key not in names:
            if unknown is not None and prefix + key not in RETIRED:
                unknown.append(prefix + key)
            continue
        current = getattr(default, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            value = options_from_dict(value, type(current), unknown, prefix + key + ".")
        elif isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return dataclasses.replace(default, **kwargs)
