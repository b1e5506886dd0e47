"""Saved results are data: what `core.io.archive` writes comes back exactly, and nothing in a file runs code."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from core.io import archive
from tests.helpers import assert_same_tree


@dataclass(frozen=True)
class Settings:
    name: str = "a"
    weight: float = 0.5


@dataclass
class Record:
    settings: Settings
    arrays: list
    table: dict
    pair: tuple
    where: Path
    count: np.int64
    notes: list = field(default_factory=list)


class Trap:
    """Unpickling this creates the marker file: proof that a reader ran code from the file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def round_trip(obj, types):
    buf = io.BytesIO()
    archive.save(buf, obj, {"magic": "test"})
    buf.seek(0)
    return archive.load(buf, types)


def test_a_tree_comes_back_exactly_with_its_types():
    rng = np.random.default_rng(0)
    rec = Record(
        settings=Settings("b", float("nan")),
        arrays=[rng.normal(size=(5, 2)), np.zeros((0, 2)), rng.normal(size=(1, 2))],  # packed into one array
        table={0: np.arange(3, dtype=np.int32), "mixed": [np.ones(2, np.uint8), np.ones((2, 2))], (1, 2): None},
        pair=(np.float32(1.5), True),
        where=Path("/some/where"),
        count=np.int64(7),
        notes=["x", 1, 2.0],
    )
    header, back = round_trip(rec, (Record, Settings))
    assert header == {"magic": "test"}
    assert_same_tree(rec, back)


def test_a_type_the_reader_does_not_list_is_refused():
    with pytest.raises(archive.ArchiveError, match="does not accept"):
        round_trip(Record(Settings(), [], {}, (), Path("."), np.int64(0)), (Record,))


def test_values_that_are_not_data_are_not_saved():
    with pytest.raises(archive.ArchiveError, match="objects"):
        archive.save(io.BytesIO(), np.array([object()]), {})
    with pytest.raises(archive.ArchiveError, match="type"):
        archive.save(io.BytesIO(), {"f": print}, {})


def test_a_crafted_file_runs_no_code(tmp_path):
    marker = tmp_path / "ran"
    outline = {"root": {"$": "array", "key": "a0"}}
    # an object array is stored as a pickle inside the .npz
    np.savez(tmp_path / "trap.npz", outline=np.array(json.dumps(outline)), a0=np.array([Trap(marker)], dtype=object))
    with pytest.raises(archive.ArchiveError, match="readable"):
        archive.load(tmp_path / "trap.npz", (Record,))
    # a plain pickle under the same name
    import pickle

    (tmp_path / "trap2.npz").write_bytes(pickle.dumps(Trap(marker)))
    with pytest.raises(archive.ArchiveError):
        archive.load(tmp_path / "trap2.npz", (Record,))
    # an outline that names a function instead of a listed dataclass
    outline = {"root": {"$": "dataclass", "type": "system", "v": {"command": f"touch {marker}"}}}
    np.savez(tmp_path / "trap3.npz", outline=np.array(json.dumps(outline)))
    with pytest.raises(archive.ArchiveError, match="does not accept"):
        archive.load(tmp_path / "trap3.npz", (Record,))
    assert not marker.exists()


def test_fields_of_another_version_are_a_clear_error(tmp_path):
    outline = {"root": {"$": "dataclass", "type": "Settings", "v": {"name": "a", "colour": "red"}}}
    np.savez(tmp_path / "old.npz", outline=np.array(json.dumps(outline)))
    with pytest.raises(archive.ArchiveError, match="another version"):
        archive.load(tmp_path / "old.npz", (Settings,))
