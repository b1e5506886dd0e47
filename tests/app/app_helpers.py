"""Helpers shared by the app tests (imported by name, like tests/io/io_scenes.py)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "resources" / "samples" / "kitti06"
N_FRAMES = 6


def have_display() -> bool:
    if os.environ.get("QT_QPA_PLATFORM", "") in ("offscreen", "minimal"):
        return False
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def copy_sample(dst: Path, n: int = N_FRAMES) -> Path:
    """The first n frames of the bundled sample and its calib.txt (copy2 keeps mtimes: caches stay valid)."""
    dst.mkdir(parents=True, exist_ok=True)
    frames = sorted(SAMPLE.glob("*.png"))[:n]
    for f in frames + [SAMPLE / "calib.txt"]:
        shutil.copy2(f, dst / f.name)
    return dst


def pixel_std(img) -> float:
    """Standard deviation of the pixel values of a QImage: ~0 for a blank (one-colour) image."""
    from PySide6.QtGui import QImage

    img = img.convertToFormat(QImage.Format_RGB32)
    w, h = img.width(), img.height()
    a = np.frombuffer(img.constBits(), np.uint8, count=img.sizeInBytes()).reshape(h, img.bytesPerLine())
    return float(a[:, : 4 * w].reshape(h, w, 4)[..., :3].std())


def wait_until(pred, timeout: float = 60.0) -> bool:
    from app.launcher import wait_until as _wait

    return _wait(pred, timeout)


def make_window(**kw):
    from app.main_window import MainWindow

    w = MainWindow(**kw)
    w.ask_before_closing = False  # tests close windows with results they never save
    w.resize(1500, 950)
    w.show()
    wait_until(lambda: w.isVisible(), 5)
    return w


class RunProbe:
    """Heartbeat on the GUI thread, plus a resize + repaint in every stage of the run."""

    def __init__(self, window):
        from PySide6.QtCore import QTimer

        self.window = window
        self.gaps: dict[str, float] = {}
        self.repaints: dict[str, float] = {}
        self.stages: list[str] = []
        self.status_texts: list[str] = []  # what the status bar said while running
        self.etas: dict[str, str] = {}  # a stage's detail text seen while it ran (its ETA)
        self._last = time.perf_counter()
        self.timer = QTimer(interval=20)
        self.timer.timeout.connect(self._beat)
        self.timer.start()

    def _beat(self):
        now = time.perf_counter()
        stage = self.window.progress_panel.running_stage() if self.window.is_running() else None
        if stage is not None:
            self.gaps[stage] = max(self.gaps.get(stage, 0.0), now - self._last)
            text = self.window.stage_label.text()
            if text not in self.status_texts:
                self.status_texts.append(text)
            detail = self.window.progress_panel.eta_text(stage)
            if "ETA" in detail:
                self.etas[stage] = detail
            if stage not in self.stages:
                self.stages.append(stage)
                w, h = self.window.width(), self.window.height()
                self.window.resize(w - 40 if len(self.stages) % 2 else w + 40, h)
                self.repaints[stage] = pixel_std(self.window.grab().toImage())
                now = time.perf_counter()  # the probe's own repaint is not a stall of the app
        self._last = now

    def stop(self):
        self.timer.stop()
