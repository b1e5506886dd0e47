"""`linea [PATH] [options]`: open the main window, or script it for CI and the README screenshots.

With `--run --screenshot OUT.png --exit` it opens the window, runs, saves a
screenshot of the whole window and exits with the exit codes of `linea
reconstruct` (`core.errors`). The README screenshots are made with

    xvfb-run -a -s "-screen 0 1600x1000x24" linea resources/samples/kitti06 --run --method vc --virtual-cameras on \\
        --select 7 --screenshot resources/screenshots/main_window.png \\
        --screenshot-inspector resources/screenshots/triplet_inspector.png \\
        --screenshot-3d resources/screenshots/scene_3d.png --exit
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from PySide6.QtCore import QEventLoop, QTimer
from PySide6.QtGui import QImage
from PySide6.QtWidgets import QApplication

from core.errors import EXIT_CANCELLED, EXIT_INPUT, EXIT_INTERNAL, EXIT_OK, EXIT_RECONSTRUCTION, InputError
from core.methods import CHOICES as METHOD_CHOICES
from core.pipeline import Intrinsics, PipelineOptions
from core.solver import VIRTUAL_CAMERAS

from . import style
from .main_window import MainWindow


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="linea", description="Linea: global structure from motion for collinear cameras. "
                                "Opens the desktop application (subcommands: reconstruct, benchmark).")
    p.add_argument("path", nargs="?", help="image folder, COLMAP database (.db), track file (.mat) or project folder")
    p.add_argument("--run", action="store_true", help="run the pipeline as soon as the window is open")
    p.add_argument("--exit", action="store_true", help="quit when the run (and screenshots) are done; exit code 0 on success")
    p.add_argument("--screenshot", metavar="PNG", help="save a screenshot of the whole window (after --run)")
    p.add_argument("--screenshot-inspector", metavar="PNG", help="open the triplet inspector and save a screenshot of it")
    p.add_argument("--screenshot-3d", metavar="PNG", help="save a screenshot of the 3D view")
    p.add_argument("--screenshot-views", metavar="DIR",
                   help="save window.png, and graph.png, cover.png and scene.png at 1600x1000, here")
    p.add_argument("--triplet", type=int, help="triplet for --screenshot-inspector (default: the first collinear one with a virtual camera)")
    p.add_argument("--select", type=int, metavar="CAMERA", help="select this camera before the screenshots")
    p.add_argument("--size", help="window size WxH (default 1600x1000, or less to fit the screen)")
    p.add_argument("--save-project", metavar="DIR", help="save the project here after the run")
    g = p.add_argument_group("settings (default: core's defaults, as in linea reconstruct)")
    g.add_argument("--method", choices=METHOD_CHOICES)
    g.add_argument("--virtual-cameras", choices=VIRTUAL_CAMERAS)
    cal = g.add_mutually_exclusive_group()
    cal.add_argument("--calibration", metavar="FILE")
    cal.add_argument("--focal", type=float, metavar="PX")
    cal.add_argument("--uncalibrated", action="store_true")
    g.add_argument("--pairing", choices=["sequential", "exhaustive"])
    g.add_argument("--overlap", type=int)
    g.add_argument("--no-ba", action="store_true")
    g.add_argument("--threads", type=int)
    g.add_argument("--seed", type=int)
    g.add_argument("--in-process-ba", action="store_true", help=argparse.SUPPRESS)
    return p


def _apply_cli_settings(window: MainWindow, a) -> None:
    s = window.settings
    try:
        o = s.options()
    except InputError:
        o = PipelineOptions()
    fe = o.frontend
    if a.pairing:
        fe = replace(fe, pairing=a.pairing)
    if a.overlap:
        fe = replace(fe, overlap=a.overlap)
    if a.threads:
        fe = replace(fe, threads=a.threads)
    o = replace(o, frontend=fe)
    if a.method:
        o = replace(o, method=a.method)
    if a.virtual_cameras:
        o = replace(o, solver=replace(o.solver, virtual_cameras=a.virtual_cameras))
    if a.calibration is not None or a.focal is not None or a.uncalibrated:
        o = replace(o, intrinsics=Intrinsics.from_flags(a.calibration and str(Path(a.calibration).resolve()),
                                                        a.focal, a.uncalibrated))
    if a.no_ba:
        o = replace(o, bundle_adjustment=False)
    if a.seed is not None:
        o = replace(o, seed=a.seed)
    s.set_options(o)


def wait_until(predicate, timeout_s: float, app=None) -> bool:
    """Process events until predicate() holds (or the timeout): for scripts and tests, never inside a slot."""
    app = app or QApplication.instance()
    t0 = time.perf_counter()
    while not predicate():
        if time.perf_counter() - t0 > timeout_s:
            return False
        app.processEvents(QEventLoop.AllEvents, 50)
        time.sleep(0.01)
    return True


def take_screenshots(window: MainWindow, a) -> list[str]:
    """The screenshots asked for on the command line; returns the files written."""
    out = []
    app = QApplication.instance()
    if a.select is not None and window.result is not None:
        window.selection.select_camera(a.select, "cli")
    wait_until(lambda: False, 0.4, app)  # let the views settle and the GL view render

    def save(img: QImage, path: str):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        if not img.save(path):
            raise OSError(f"cannot write {path}")
        out.append(path)

    if a.screenshot:
        save(window.grab_window(), a.screenshot)
    if a.screenshot_3d:  # the 3D view alone, maximised in the window, so the PNG has room
        window.maximise_view("scene")
        wait_until(lambda: False, 0.3, app)  # let the layout give the 3D view its new size first
        window.scene_view.reset_view()
        wait_until(lambda: False, 0.3, app)
        save(window.grab_view("scene"), a.screenshot_3d)
        window.maximise_view(None)
        wait_until(lambda: False, 0.2, app)
    if a.screenshot_views:
        out.extend(str(p) for p in window.export_pngs(a.screenshot_views, size=(1600, 1000)))
    if a.screenshot_inspector and window.result is not None:
        k = a.triplet
        if k is None:
            c = window.result.cover
            v = window.result.averaged.virtual
            cands = list(v.anchor) if v is not None and v.n else list(c.kept.nonzero()[0])
            k = int(cands[len(cands) // 2]) if cands else 0
        window.open_inspector(k)
        dlg = window.inspector
        dlg.resize(1400, 900)
        wait_until(lambda: not dlg.busy, 120, app)  # what the virtual cameras changed, computed on its thread
        wait_until(lambda: False, 0.4, app)
        save(dlg.grab().toImage(), a.screenshot_inspector)
    return out


def launch(argv: list[str] | None = None) -> int:
    """`linea [PATH] [options]`: open the window (see _parser for the scripted form)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv)
    platform = os.environ.get("QT_QPA_PLATFORM", "")
    no_display = sys.platform.startswith("linux") and not platform and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if platform in ("offscreen", "minimal") or no_display:  # Qt would abort without a word worth reading
        print("linea: the desktop application needs a display (its 3D view uses OpenGL). Without one, use "
              "`linea reconstruct INPUT --out DIR`, or run the window under Xvfb: "
              "xvfb-run -a linea FOLDER --run --screenshot out.png --exit", file=sys.stderr)
        return EXIT_INPUT
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    for h in logging.getLogger().handlers:  # the terminal gets info and up; debug lines only in the panel
        if h.level == logging.NOTSET:
            h.setLevel(logging.INFO)
    app = QApplication.instance() or QApplication([sys.argv[0]] + [])
    app.setApplicationName("Linea")
    app.setOrganizationName("Linea")
    app.setDesktopFileName("linea")
    style.apply_theme(app)
    headless = bool(a.exit)
    w = MainWindow(headless=headless, ba_in_subprocess=not a.in_process_ba)
    try:
        if a.size:
            width, height = (int(x) for x in a.size.lower().split("x"))
            w.resize(width, height)
    except ValueError:
        print(f"linea: --size must be WxH, not {a.size}", file=sys.stderr)
        return EXIT_INPUT
    w.show()
    if a.path:
        if not w.open_path(a.path) and headless:
            return EXIT_INPUT
    try:
        _apply_cli_settings(w, a)
    except InputError as e:  # --focal 0
        print(f"linea: {e}", file=sys.stderr)
        return EXIT_INPUT
    code = {"value": EXIT_OK}

    def finish(outcome: str):
        if outcome == "done":
            try:
                if a.save_project and not w.save_project_as(a.save_project):
                    code["value"] = EXIT_INPUT
                for p in take_screenshots(w, a):
                    print(p)
            except OSError as e:
                print(f"linea: {e}", file=sys.stderr)
                code["value"] = EXIT_INPUT
        elif outcome == "cancelled":
            code["value"] = EXIT_CANCELLED
        else:  # the same exit codes as `linea reconstruct`
            title = (w.last_error or ("", ""))[0]
            code["value"] = {"Cannot reconstruct": EXIT_RECONSTRUCTION, "Internal error": EXIT_INTERNAL}.get(title, EXIT_INPUT)
        if a.exit:
            w.close()
            app.exit(code["value"])

    if a.run:
        w.run_finished.connect(finish)
        QTimer.singleShot(0, lambda: (w.run() or (a.exit and finish("failed"))))
    elif a.exit:
        QTimer.singleShot(0, lambda: finish("done"))
    rc = app.exec()
    return code["value"] if a.exit else rc


def gui_main() -> int:
    """Entry point for `[project.gui-scripts]`: always the GUI."""
    return launch(sys.argv[1:])
