"""Fuzzing the COLMAP database import: any damaged database gives a valid ViewGraph or an InputError naming it.

Each example starts from a small valid database (a synthetic scene written
with write_database: calibrated with one shared PINHOLE camera, or
uncalibrated with one SIMPLE_RADIAL camera per image), then applies a drawn
list of damages through sqlite: dropped tables and columns, deleted or extra
rows, NULL / text / blob / out-of-range values in any column (tables are
rebuilt without their constraints when a value needs it), camera and image
ids that do not match, keypoint blobs of the wrong length or with NaN,
matches and inliers that index missing keypoints, self pairs, damaged F/E
blobs and configs, cleared geometries (so Linea verifies the matches itself),
and finally random bytes overwritten in the file or a truncated file.
The reader is called as `linea reconstruct db` calls it, and half of the time
as with `--focal`, which passes K in the order pipeline._database_images gives.
"""

from __future__ import annotations

import functools
import shutil
import sqlite3
import tempfile
import warnings
from pathlib import Path

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from core.errors import InputError
from core.frontend.database import read_database
from core.io.colmap_db import MAX_IMAGE_ID, write_database
from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure
from fuzz_support import call_reader, folder_state, fuzz_settings, scratch

TABLES = ["cameras", "images", "keypoints", "matches", "two_view_geometries", "descriptors", "rigs", "frames",
          "frame_data", "rig_sensors", "pose_priors"]
COLUMNS = {
    "cameras": ["camera_id", "model", "width", "height", "params", "prior_focal_length"],
    "images": ["image_id", "name", "camera_id"],
    "keypoints": ["image_id", "rows", "cols", "data"],
    "matches": ["pair_id", "rows", "cols", "data"],
    "two_view_geometries": ["pair_id", "rows", "cols", "data", "config", "F", "E"],
}
NAMES = ["database.db", "scan #1.db", "a?b.db", "100%.db", "straße 東京.db", "d" * 150 + ".db"]


@functools.lru_cache(maxsize=None)
def base_database(kind: str) -> bytes:
    """The bytes of a small valid database: 4 images, every pair with 15+ inliers."""
    scene = make_scene(SceneOptions(layout="random", n_cameras=4, n_points=100, seed=5))
    graph = measure(scene, MeasureOptions(calibrated=kind == "calibrated", exact=True, outlier_fraction=0.1))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "base.db"
        write_database(graph, path, shared_camera=kind == "calibrated")
        con = sqlite3.connect(path)
        con.execute("PRAGMA journal_mode=DELETE")  # one self-contained file to copy
        con.close()
        return path.read_bytes()


def pid(i: int, j: int) -> int:
    return i * MAX_IMAGE_ID + j


def f64(values) -> bytes:
    return np.asarray(values, np.float64).tobytes()


values = st.one_of(
    st.none(),
    st.sampled_from([0, 1, 2, 3, 4, 5, -1, 99, 2**31 - 1, 2**31, 2**63 - 1, -2**63, pid(1, 2), pid(2, 1), pid(1, 1),
                     pid(1, 99), pid(0, 1)]),
    st.integers(-2**63, 2**63 - 1),
    st.sampled_from([0.5, 1.5, -2.0, 1e300, 4.0]),
    st.sampled_from(["", "abc", "1", "東京.png", "PINHOLE", "img 1.png"]),
    st.binary(max_size=80),
    st.sampled_from([f64([np.nan, 700, 50, 50]), f64([700, 700, 512, 384]), f64([0, 0, 0, 0]), f64([-5, 1, 2, 3]),
                     f64([1e300, 1e300, 5e-324, 1]), f64([700, 512, 384, 10.0]), f64([700] * 3), f64([np.inf] * 9),
                     np.zeros((3, 2), np.uint32).tobytes(), np.full((20, 2), 2**32 - 1, np.uint32).tobytes(),
                     np.full((30, 2), np.nan, np.float32).tobytes(), np.full((30, 2), 3e38, np.float32).tobytes()]),
)


def loosen(con, table: str) -> None:
    """Rebuild `table` with the same columns but no NOT NULL / UNIQUE / PRIMARY KEY constraints."""
    con.executescript(f"CREATE TABLE loose_{table} AS SELECT * FROM {table}; DROP TABLE {table}; "
                      f"ALTER TABLE loose_{table} RENAME TO {table};")


def nth_rowid(con, table: str, k: int):
    rows = [r[0] for r in con.execute(f"SELECT rowid FROM {table} ORDER BY rowid")]
    return rows[k % len(rows)] if rows else None


@st.composite
def damage(draw):
    """One damage: a function of an sqlite connection."""
    kind = draw(st.sampled_from(["set", "set", "set", "set", "drop_table", "drop_column", "delete_rows", "insert",
                                 "keypoints", "keypoints", "pairs", "pairs", "camera", "ids", "geometry", "clear_tvgs"]))
    k = draw(st.integers(0, 20))
    if kind == "set":
        table = draw(st.sampled_from(list(COLUMNS)))
        column = draw(st.sampled_from(COLUMNS[table]))
        value = draw(values)
        every = draw(st.integers(0, 4)) == 0

        def op(con):
            where = "" if every else f" WHERE rowid = {nth_rowid(con, table, k)}"
            try:
                con.execute(f"UPDATE {table} SET {column} = ?{where}", (value,))
            except sqlite3.IntegrityError:
                loosen(con, table)
                con.execute(f"UPDATE {table} SET {column} = ?{'' if every else f' WHERE rowid = {nth_rowid(con, table, k)}'}",
                            (value,))
    elif kind == "drop_table":
        table = draw(st.sampled_from(TABLES))

        def op(con):
            con.execute(f"DROP TABLE {table}")
    elif kind == "drop_column":
        table = draw(st.sampled_from(list(COLUMNS)))
        column = draw(st.sampled_from(COLUMNS[table]))

        def op(con):
            loosen(con, table)
            con.execute(f"ALTER TABLE {table} DROP COLUMN {column}")
    elif kind == "delete_rows":
        table = draw(st.sampled_from(list(COLUMNS)))
        every = draw(st.booleans())

        def op(con):
            con.execute(f"DELETE FROM {table}" + ("" if every else f" WHERE rowid = {nth_rowid(con, table, k)}"))
    elif kind == "insert":
        table = draw(st.sampled_from(list(COLUMNS)))
        row = [draw(values) for _ in COLUMNS[table]]

        def op(con):
            try:
                con.execute(f"INSERT INTO {table} ({', '.join(COLUMNS[table])}) VALUES ({', '.join('?' * len(row))})", row)
            except sqlite3.IntegrityError:
                loosen(con, table)
                con.execute(f"INSERT INTO {table} ({', '.join(COLUMNS[table])}) VALUES ({', '.join('?' * len(row))})", row)
    elif kind == "keypoints":
        what = draw(st.sampled_from(["nan", "inf", "huge", "negative", "short", "odd_bytes", "rows", "cols", "zero_rows",
                                     "empty", "six_cols", "duplicate"]))
        delta = draw(st.sampled_from([-1, 1, 1000, -1000]))

        def op(con):
            r = nth_rowid(con, "keypoints", k)
            rows, cols, data = con.execute("SELECT rows, cols, data FROM keypoints WHERE rowid = ?", (r,)).fetchone()
            a = np.frombuffer(data, np.float32).reshape(rows, cols).copy()
            if what in ("nan", "inf", "huge", "negative"):
                a[k % len(a), k % cols] = {"nan": np.nan, "inf": np.inf, "huge": 3e38, "negative": -1e6}[what]
            elif what == "duplicate":
                a[:] = a[0]
            elif what == "six_cols":
                a = np.concatenate([a[:, :2], np.ones((len(a), 4), np.float32)], axis=1)
            data = a.tobytes()
            rows, cols = a.shape
            if what == "short":
                data = data[:-8]
            elif what == "odd_bytes":
                data = data + b"\x01"
            elif what == "rows":
                rows += delta
            elif what == "cols":
                cols = 3
            elif what == "zero_rows":
                rows = 0
            elif what == "empty":
                rows, data = 0, b""
            con.execute("UPDATE keypoints SET rows = ?, cols = ?, data = ? WHERE rowid = ?", (rows, cols, data, r))
    elif kind == "pairs":
        table = draw(st.sampled_from(["matches", "two_view_geometries"]))
        what = draw(st.sampled_from(["past_end", "max", "cols", "short", "odd_bytes", "rows", "self", "reversed",
                                     "missing_image", "negative", "zero", "few"]))

        def op(con):
            r = nth_rowid(con, table, k)
            pair, rows, cols, data = con.execute(f"SELECT pair_id, rows, cols, data FROM {table} WHERE rowid = ?", (r,)).fetchone()
            m = np.frombuffer(data or b"", np.uint32).reshape(-1, 2).copy()
            i, j = pair // MAX_IMAGE_ID, pair % MAX_IMAGE_ID
            if what == "past_end" and len(m):
                m[k % len(m), k % 2] = 10**6
            elif what == "max" and len(m):
                m[:, 1] = 2**32 - 1
            elif what == "few":
                m = m[:3]
            data = m.tobytes()
            rows, cols = m.shape
            if what == "cols":
                rows, cols = m.size // 3, 3
            elif what == "short":
                data = data[:-4]
            elif what == "odd_bytes":
                data = data + b"\x00\x01"
            elif what == "rows":
                rows += 1
            elif what == "self":
                pair = pid(i, i)
            elif what == "reversed":
                pair = pid(j, i)
            elif what == "missing_image":
                pair = pid(i, 99)
            elif what == "negative":
                pair = -pair
            elif what == "zero":
                pair = 0
            try:
                con.execute(f"UPDATE {table} SET pair_id = ?, rows = ?, cols = ?, data = ? WHERE rowid = ?",
                            (pair, rows, cols, data, r))
            except sqlite3.IntegrityError:  # pair_id already taken
                con.execute(f"UPDATE {table} SET rows = ?, cols = ?, data = ? WHERE rowid = ?", (rows, cols, data, r))
    elif kind == "camera":
        what = draw(st.sampled_from(["model", "params", "size", "prior", "distortion"]))
        model = draw(st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7, 11, 17, 18, -1, 1000]))
        params = draw(st.sampled_from([[700.0, 512, 384], [700.0, 700, 512, 384], [700.0, 512, 384, 0.3],
                                       [700.0, 512, 384, 1e30], [700.0, 512, 384, np.nan], [1e-300, 512, 384, 0],
                                       [700.0, 512, 384, -0.9, 2.0], [700.0] * 8, [700.0] * 12, [], [0.0] * 4]))
        size = draw(st.sampled_from([(1024, 768), (0, 768), (1024, 0), (-1, 5), (2**62, 2**62), (1, 1)]))
        radial = draw(st.sampled_from([0.05, -0.3, 5.0, -50.0, 1e30, np.nan, np.inf]))

        def op(con):
            r = nth_rowid(con, "cameras", k)
            if what == "model":
                con.execute("UPDATE cameras SET model = ? WHERE rowid = ?", (model, r))
            elif what == "params":
                con.execute("UPDATE cameras SET params = ? WHERE rowid = ?", (f64(params), r))
            elif what == "size":
                con.execute("UPDATE cameras SET width = ?, height = ? WHERE rowid = ?", (*size, r))
            elif what == "prior":
                con.execute("UPDATE cameras SET prior_focal_length = ? WHERE rowid = ?", (1 - k % 2, r))
            else:  # a distorted SIMPLE_RADIAL camera: keypoints go through cam_from_img and F is re-fitted
                con.execute("UPDATE cameras SET model = 2, params = ? WHERE rowid = ?", (f64([700.0, 512, 384, radial]), r))
    elif kind == "ids":
        what = draw(st.sampled_from(["camera_missing", "image_id", "swap_names", "same_name", "name"]))
        name = draw(st.sampled_from(["", "東京 1.png", "a" * 300, "frame10.png", "frame2.png", "\x00"]))

        def op(con):
            r = nth_rowid(con, "images", k)
            if what == "camera_missing":
                con.execute("UPDATE images SET camera_id = 77 WHERE rowid = ?", (r,))
            elif what == "image_id":
                con.execute("UPDATE images SET image_id = 40 WHERE rowid = ?", (r,))
            elif what == "swap_names":
                a, b = [x[0] for x in con.execute("SELECT name FROM images LIMIT 2")]
                con.execute("UPDATE images SET name = 'tmp' WHERE name = ?", (a,))
                con.execute("UPDATE images SET name = ? WHERE name = ?", (a, b))
                con.execute("UPDATE images SET name = ? WHERE name = 'tmp'", (b,))
            elif what == "same_name":
                loosen(con, "images")
                con.execute("UPDATE images SET name = 'same.png'")
            else:
                con.execute("UPDATE images SET name = ? WHERE rowid = ?", (name, r))
    elif kind == "geometry":
        column = draw(st.sampled_from(["F", "E", "config"]))
        value = draw(st.sampled_from([f64(np.full(9, np.nan)), f64(np.zeros(9)), f64(np.eye(3) * 1e-320),
                                      f64(np.eye(3) * 1e308), f64(np.eye(3)), b"\x00" * 71, "x" * 72, None])
                     if column != "config" else st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7, 8, -1, 99, None, "two"]))

        def op(con):
            con.execute(f"UPDATE two_view_geometries SET {column} = ? WHERE rowid = ?",
                        (value, nth_rowid(con, "two_view_geometries", k)))
    else:
        def op(con):
            con.execute("DELETE FROM two_view_geometries")
    op.label = kind  # shown by hypothesis when an example fails
    return op


@st.composite
def damaged_database(draw) -> tuple[bytes, list]:
    ops = draw(st.lists(damage(), min_size=0, max_size=4))
    return base_database(draw(st.sampled_from(["calibrated", "uncalibrated"]))), ops


@st.composite
def byte_damage(draw):
    kind = draw(st.sampled_from(["none", "none", "none", "overwrite", "header", "truncate"]))
    if kind == "none":
        return []
    if kind == "truncate":
        return [("truncate", draw(st.floats(0, 1)))]
    if kind == "header":
        return [("at", draw(st.integers(0, 99)), draw(st.binary(min_size=1, max_size=4)))]
    return [("at", draw(st.integers(0, 10**6)), draw(st.binary(min_size=1, max_size=16)))
            for _ in range(draw(st.integers(1, 6)))]


def apply(path: Path, ops, raw) -> None:
    con = sqlite3.connect(path)
    for op in ops:
        try:
            op(con)
        except (sqlite3.Error, TypeError, ValueError, IndexError, ZeroDivisionError):
            pass  # this damage does not apply any more (table dropped, no rows, ...)
    con.commit()
    con.close()
    data = bytearray(path.read_bytes())
    for d in raw:
        if d[0] == "truncate":
            data = data[:int(d[1] * len(data))]
        else:
            at = d[1] % max(len(data), 1)
            data[at:at + len(d[2])] = d[2]
    path.write_bytes(bytes(data))


def database_K(path: Path):
    """K as `linea reconstruct db --focal 800` passes it (pipeline._database_images order), or None."""
    from core.io.calibration import K_from_focal
    from core.pipeline import _database_images

    try:
        _, sizes = _database_images(path)
        return K_from_focal(800.0, np.maximum(sizes.astype(float), 1.0))
    except InputError:
        return None


def check_graph(g, n_min: int = 3, min_inliers: int = 15) -> None:
    n = g.n_images
    assert n >= n_min and len(g.names) == n == len(g.keypoints) and all(isinstance(s, str) for s in g.names)
    assert g.sizes.shape == (n, 2) and np.all(np.isfinite(g.sizes)) and np.all(g.sizes > 0), g.sizes
    for kp in g.keypoints:
        assert kp.ndim == 2 and kp.shape[1] == 2 and np.all(np.isfinite(kp)), kp
    P = len(g.pairs)
    assert g.pairs.shape == (P, 2) and g.pairs.dtype.kind == "i"
    assert np.all(0 <= g.pairs[:, 0]) and np.all(g.pairs[:, 0] < g.pairs[:, 1]) and np.all(g.pairs[:, 1] < n), g.pairs
    assert len({tuple(p) for p in g.pairs.tolist()}) == P
    assert g.F.shape == (P, 3, 3) and np.all(np.isfinite(g.F)), g.F
    np.testing.assert_allclose(np.linalg.norm(g.F, axis=(1, 2)), 1.0, rtol=1e-6)
    assert len(g.inliers) == P and len(g.putative) == P
    for (i, j), m, put in zip(g.pairs, g.inliers, g.putative):
        for a in (m, put):
            assert a.ndim == 2 and a.shape[1] == 2 and a.dtype.kind in "iu"
            if len(a):
                assert a.min() >= 0 and a[:, 0].max() < len(g.keypoints[i]) and a[:, 1].max() < len(g.keypoints[j])
        assert len(m) >= min_inliers
    if g.K is not None:
        assert g.K.shape == (n, 3, 3) and np.all(np.isfinite(g.K)) and np.all(g.K[:, 0, 0] > 0) and np.all(g.K[:, 1, 1] > 0)
        assert g.E is not None and g.E.shape == (P, 3, 3) and np.all(np.isfinite(g.E))
    assert len(g.info["image_ids"]) == n


def without_sqlite_side_files(state: dict) -> dict:
    # reading a WAL database read-only leaves empty -wal / -shm files (see the report); ignore them here
    return {k: v for k, v in state.items() if not k.endswith(("-wal", "-shm"))}


@given(damaged_database(), byte_damage(), st.sampled_from(NAMES), st.booleans())
@fuzz_settings(deadline_s=10.0)
def test_damaged_databases(case, raw, name, with_focal):
    base, ops = case
    with scratch() as d:
        path = d / name
        path.write_bytes(base)
        apply(path, ops, raw)
        before = without_sqlite_side_files(folder_state(d))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            K = database_K(path) if with_focal else None
            g = call_reader(read_database, path, K=K)
        if g is not None:
            check_graph(g)
        assert without_sqlite_side_files(folder_state(d)) == before, "the reader changed its input folder"


def test_the_base_databases_read_and_pass_the_invariants():
    with scratch() as d:
        for kind in ("calibrated", "uncalibrated"):
            path = d / f"{kind}.db"
            path.write_bytes(base_database(kind))
            g = read_database(path)
            check_graph(g)
            assert g.n_images == 4 and len(g.pairs) == 6 and g.calibrated == (kind == "calibrated")
