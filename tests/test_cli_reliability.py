"""`linea reconstruct` on the folders users really have, and Ctrl-C at every stage.

Each bad input ends in one line, the documented exit code, no traceback and
no partial output; an interrupted run leaves the previous output as it was.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO, data_path
from tests.test_reconstruct_cli import KITTI, assert_clean_failure, cli, kitti_frames

CALIB = REPO / "resources" / "samples" / "kitti06" / "calib.txt"  # the same file as the KITTI 06 dataset's; bundled


def no_temporary_folders(parent: Path) -> bool:
    return not [p.name for p in parent.iterdir() if p.name.startswith(".")]


def test_a_focal_length_that_is_no_length(tmp_path):
    """A focal length that is no length: one line, exit 2, nothing written (argparse refuses two sources)."""
    out = tmp_path / "out"
    for flags, words in ((["--focal", "0"], "positive number of pixels"),
                         (["--focal", "nan"], "positive number of pixels")):
        assert_clean_failure(cli("reconstruct", CALIB.parent, "--out", out, *flags), out, 2, words)


def test_hostile_names_for_images_and_output(tmp_path):
    """Spaces, unicode, shell characters and a 200-character name, in the images and in the output path."""
    src = kitti_frames(tmp_path, range(6))
    folder = tmp_path / "my photos (été) #1"
    folder.mkdir()
    names = ["a b.png", "straße 東京.png", "$(echo x);.png", "%s%n.png", "'quote\".png", "z" * 200 + ".png"]
    for p, name in zip(sorted(src.iterdir()), names):
        shutil.copy(p, folder / name)
    out = tmp_path / "out put ü"
    p = cli("reconstruct", folder, "--out", out, "--calibration", CALIB, "--no-ba", "-q")
    assert p.returncode == 0, p.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["n_registered"] == 6
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert sorted(im.name for im in rec.images.values()) == sorted(names)


def test_duplicate_images_are_skipped_and_named(tmp_path):
    folder = kitti_frames(tmp_path, range(5))
    shutil.copy(folder / "000002.png", folder / "copy of frame 2.png")
    p = cli("reconstruct", folder, "--out", tmp_path / "o", "--calibration", CALIB, "--no-ba", "-q")
    assert p.returncode == 0, p.stderr
    assert "skipping copy of frame 2.png, a byte-for-byte copy of 000002.png" in p.stderr
    assert json.loads((tmp_path / "o" / "report.json").read_text())["n_images"] == 5


def test_images_of_different_sizes_in_one_folder(tmp_path):
    """A second camera at another resolution: each image gets its own size and centred intrinsics."""
    folder = kitti_frames(tmp_path, range(6))
    for name in ("000003.png", "000004.png", "000005.png"):
        im = Image.open(folder / name)
        im.resize((im.width * 3 // 4, im.height * 3 // 4), Image.LANCZOS).save(folder / name)
    p = cli("reconstruct", folder, "--out", tmp_path / "o", "--focal", "718", "--no-ba", "-q")
    assert p.returncode == 0, p.stderr
    cams = json.loads((tmp_path / "o" / "cameras.json").read_text())
    assert len(cams) == 6
    centres = {c["name"]: np.array(c["K"])[:2, 2] for c in cams}
    w, h = Image.open(folder / "000000.png").size
    np.testing.assert_allclose(centres["000000.png"], [(w - 1) / 2, (h - 1) / 2])
    np.testing.assert_allclose(centres["000004.png"], [(w * 3 // 4 - 1) / 2, (h * 3 // 4 - 1) / 2])


def test_no_overlap_at_all(tmp_path):
    """Three scenes that share nothing: a one-line refusal, exit 3, no output."""
    folder = tmp_path / "unrelated"
    folder.mkdir()
    shutil.copy(data_path(KITTI, "image_l", "000000.png"), folder / "a.png")
    for k, name in enumerate(["b.png", "c.png", "d.png"]):
        rng = np.random.default_rng(k)
        noise = rng.integers(0, 256, size=(240, 320), dtype=np.uint8)
        Image.fromarray(noise).save(folder / name)
    out = tmp_path / "o"
    assert_clean_failure(cli("reconstruct", folder, "--out", out, "--focal", "500"), out, 3, "")


def test_unwritable_output_folder(tmp_path):
    folder = kitti_frames(tmp_path, range(3))
    blocker = tmp_path / "a file"
    blocker.write_text("not a folder")
    out = blocker / "out"  # refused for root too, unlike permission bits
    p = cli("reconstruct", folder, "--out", out, "--calibration", CALIB, "--no-ba")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert blocker.read_text() == "not a folder" and no_temporary_folders(tmp_path / "frames")


@pytest.mark.parametrize("variables, words", [
    ({"M": np.full((6, 4), np.nan), "FN": np.zeros((9, 9))}, "nan"),
    ({"M": np.ones((6, 4)), "FN": np.zeros((6, 6))}, "fn must be 9 x 9"),
    ({"M": np.zeros((6, 4)), "FN": np.zeros((9, 9))}, "no point"),
])
def test_bad_track_files(tmp_path, variables, words):
    from scipy.io import savemat

    f = tmp_path / "tracks.mat"
    savemat(f, variables)
    assert_clean_failure(cli("reconstruct", f, "--out", tmp_path / "o"), tmp_path / "o", 2, words)


@pytest.mark.parametrize("text, words", [
    ("700 0 600\n0 700 180\n", "3x3"),
    ("P0: 1 2 3\n", "p0"),
    ("abc def ghi\n", "number"),
])
def test_bad_calibration_files(tmp_path, text, words):
    folder = kitti_frames(tmp_path, range(3))
    bad = tmp_path / "K.txt" if "P0" not in text else tmp_path / "calib.txt"
    bad.write_text(text)
    assert_clean_failure(cli("reconstruct", folder, "--out", tmp_path / "o", "--calibration", bad),
                         tmp_path / "o", 2, words)


def test_database_whose_ids_do_not_match(tmp_path):
    import sqlite3

    from core.synthetic import MeasureOptions, SceneOptions, make_scene, measure
    from core.io.colmap_db import write_database

    graph = measure(make_scene(SceneOptions(layout="ring", n_cameras=5, n_points=200, seed=1)), MeasureOptions())
    db = tmp_path / "scene.db"
    write_database(graph, db)
    con = sqlite3.connect(db)
    con.execute("UPDATE images SET camera_id = 99 WHERE image_id = 2")
    con.commit()
    con.close()
    assert_clean_failure(cli("reconstruct", db, "--out", tmp_path / "o"), tmp_path / "o", 2, "camera id")


# ---------------------------------------------------------------------------
# Ctrl-C in every stage: exit 130, the previous output untouched, no temporary folder left


def interrupt_in(stage: str, args: list, out: Path, timeout: float = 240) -> tuple[int, str, float]:
    """Run the CLI, press Ctrl-C (SIGINT to its process group, as a terminal does) once `stage` reports."""
    proc = subprocess.Popen([sys.executable, "-m", "core.cli", "reconstruct", *map(str, args), "--out", str(out),
                             "--overwrite"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            start_new_session=True,
                            # a shell running us in the background may ignore SIGINT; a terminal user does not
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines = []
    try:
        for line in proc.stderr:
            lines.append(line)
            if line.startswith(f"[{stage}]"):
                os.killpg(proc.pid, signal.SIGINT)
                break
        else:
            pytest.fail(f"the run never reached {stage}:\n" + "".join(lines))
        t0 = time.perf_counter()
        lines.extend(proc.stderr)
        code = proc.wait(timeout=timeout)
        return code, "".join(lines), time.perf_counter() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def previous_output(tmp_path_factory):
    """A folder holding an earlier result, which no interrupted run may change."""
    out = tmp_path_factory.mktemp("cancel") / "model"
    out.mkdir()
    (out / "report.json").write_text('{"earlier": true}')
    return out


def assert_interrupted(code: int, text: str, out: Path):
    assert code == 130, text
    assert "cancelled" in text.splitlines()[-1] and "Traceback" not in text, text
    assert (out / "report.json").read_text() == '{"earlier": true}'
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]
    assert no_temporary_folders(out.parent)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["features", "matching"])
def test_ctrl_c_in_the_front_end(tmp_path, previous_output, stage):
    folder = kitti_frames(tmp_path, range(12))
    code, text, waited = interrupt_in(stage, [folder, "--calibration", CALIB, "--threads", "2"], previous_output)
    assert_interrupted(code, text, previous_output)
    assert waited < 5, f"Ctrl-C took {waited:.1f} s to stop the {stage} stage"


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["cover", "averaging", "recovery", "bundle_adjustment"])
def test_ctrl_c_in_the_solver_and_refinement(previous_output, stage):
    tracks = data_path("gpsfm_tracks", "Dino 319.mat")
    code, text, waited = interrupt_in(stage, [tracks], previous_output)
    assert_interrupted(code, text, previous_output)
    assert waited < 5, f"Ctrl-C took {waited:.1f} s in {stage}"


def _modules_after(argv: list[str]) -> set[str]:
    """The modules `linea ARGV` has imported by the time it exits (it must exit before running anything)."""
    code = ("import sys\nfrom app.entry import main\ntry:\n    main(%r)\nexcept SystemExit:\n    pass\n"
            "print(' '.join(sys.modules))" % argv)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    return set(p.stdout.split())


def test_help_imports_no_solver_and_reconstruct_no_benchmark(tmp_path):
    """Issue 17: `linea --help` answers at once (no numpy, no solver), and `linea reconstruct` does not pay for
    the benchmark suites' imports."""
    mods = _modules_after(["--help"])
    assert "core.cli" in mods and not {"numpy", "core.pipeline", "PySide6"} & mods
    mods = _modules_after(["reconstruct", str(tmp_path / "missing"), "--out", str(tmp_path / "out")])
    assert "core.pipeline" in mods and not [m for m in mods if m.startswith("core.benchmark")]
