"""A progress bar per pipeline stage, with an ETA while it runs and its time (and summary) when done.

The ETA is linear in the rate measured since the stage's first finished
item, (t − t₁) / (f − f₁) × (1 − f): the time before it (starting worker
processes, writing the cache) is no part of the rate, and would have made
the estimate wrong for the whole stage. Once the fraction reaches 1 a stage
may still have steps without a fraction of their own (matching screens
baselines and builds tracks); it then shows its elapsed time, not "ETA 0".
ADMM reports iterations against its cap (it usually converges far sooner),
so its ETA is an upper bound and says so. Stages that report no fractions
(recovery) show a busy bar.
"""

from __future__ import annotations

import time

from PySide6.QtCore import QTimer
from PySide6.QtWidgets import QGridLayout, QLabel, QProgressBar, QWidget

from core.pipeline import STAGES

LABELS = {"features": "Features", "matching": "Matching", "calibration": "Self-calibration",
          "cover": "Triplet cover", "averaging": "Averaging",
          "recovery": "Recovery", "bundle_adjustment": "Bundle adjustment"}  # one per core.pipeline.STAGES
UPPER_BOUND_ETA = {"averaging"}  # fraction is iterations / max_iterations


def format_seconds(s: float) -> str:
    if s < 1:
        return f"{s:.2f} s"
    if s < 60:
        return f"{s:.1f} s"
    m, s = divmod(int(round(s)), 60)
    return f"{m} min {s:02d} s"


class StageRow:
    def __init__(self, stage: str):
        self.stage = stage
        self.name = QLabel(LABELS[stage])
        self.name.setObjectName("stageName")
        self.bar = QProgressBar()
        self.bar.setRange(0, 1000)
        self.bar.setTextVisible(False)
        self.detail = QLabel("")
        self.detail.setObjectName("muted")
        self.detail.setMinimumWidth(80)
        self.state = "pending"
        self.fraction = 0.0
        self.t0 = None
        self.first = None  # (time, fraction) of the first report of progress: where the rate is measured from
        self.message = ""
        self.summary = ""


class ProgressPanel(QWidget):
    """Rows of (stage, bar, detail); driven by the PipelineThread's signals."""

    def __init__(self, parent=None):
        super().__init__(parent)
        grid = QGridLayout(self)
        grid.setContentsMargins(10, 6, 10, 6)
        grid.setHorizontalSpacing(10)
        grid.setVerticalSpacing(3)
        self.rows = {}
        for col, s in enumerate(STAGES):
            r = StageRow(s)
            self.rows[s] = r
            grid.addWidget(r.name, 0, col)
            grid.addWidget(r.bar, 1, col)
            grid.addWidget(r.detail, 2, col)
            grid.setColumnStretch(col, 1)
            r.name.setToolTip(f"{LABELS[s]}: progress, estimated time left while it runs, its time once done")
        self._tick = QTimer(self, interval=250)
        self._tick.timeout.connect(self._refresh_running)
        self.reset()

    def reset(self):
        for r in self.rows.values():
            self._set(r, "pending", 0.0)
            r.summary = r.message = ""
            r.t0 = r.first = None
            r.detail.setText("")
            r.detail.setToolTip("")

    def start_run(self):
        self.reset()
        self._tick.start()

    def stage_started(self, stage: str):
        r = self.rows.get(stage)
        if r is None:
            return
        r.t0 = time.perf_counter()
        self._set(r, "running", 0.0)
        if stage == "recovery":
            r.bar.setRange(0, 0)  # busy
        self._refresh(r)

    def progress(self, stage: str, fraction: float, message: str):
        r = self.rows.get(stage)
        if r is None:
            return
        if r.state != "running":
            self.stage_started(stage)
        r.message = message
        r.fraction = fraction
        if r.first is None and fraction > 0:
            r.first = (time.perf_counter(), fraction)
        if r.bar.maximum() == 0:
            r.bar.setRange(0, 1000)
        r.bar.setValue(int(1000 * fraction))
        self._refresh(r)

    def stage_finished(self, stage: str, seconds: float, summary: str):
        r = self.rows.get(stage)
        if r is None:
            return
        r.bar.setRange(0, 1000)
        self._set(r, "done", 1.0)
        if summary:
            r.summary = summary
        r.detail.setText(format_seconds(seconds))
        r.detail.setToolTip(r.summary or f"{LABELS[stage]} done in {format_seconds(seconds)}")

    def stage_reused(self, stage: str, why: str):
        r = self.rows.get(stage)
        if r is None:
            return
        self._set(r, "done", 1.0)
        r.detail.setText("reused")
        r.detail.setToolTip(f"{LABELS[stage]}: {why}; the last result's output is reused")

    def end_run(self, outcome: str):
        """outcome: done | cancelled | failed. Running and pending stages show it."""
        self._tick.stop()
        for r in self.rows.values():
            if r.state == "running":
                r.bar.setRange(0, 1000)
                self._set(r, outcome if outcome != "done" else "done", r.fraction)
                r.detail.setText({"cancelled": "cancelled", "failed": "failed"}.get(outcome, r.detail.text()))

    def show_result_timings(self, timings: dict, summaries: dict | None = None):
        """Fill the rows from a finished result (e.g. a reopened project)."""
        self.reset()
        for s, r in self.rows.items():
            if s in timings:
                self._set(r, "done", 1.0)
                r.detail.setText(format_seconds(float(timings[s])))
                if summaries and s in summaries:
                    r.detail.setToolTip(summaries[s])

    # ------------------------------------------------------------------
    def _set(self, r: StageRow, state: str, fraction: float):
        r.state = state
        r.fraction = fraction
        r.bar.setValue(int(1000 * fraction))
        r.bar.setProperty("state", state)
        r.bar.style().unpolish(r.bar)
        r.bar.style().polish(r.bar)
        r.name.setEnabled(state != "pending")

    def _refresh(self, r: StageRow):
        if r.state != "running" or r.t0 is None:
            return
        now = time.perf_counter()
        f = r.fraction
        eta = None
        if r.first is not None and f < 1.0 and r.bar.maximum() > 0:
            t1, f1 = r.first
            if f - f1 > 0.02:
                eta = (now - t1) * (1 - f) / (f - f1)
        if eta is None:
            txt = format_seconds(now - r.t0)
        else:
            txt = ("≤ " if r.stage in UPPER_BOUND_ETA else "") + f"ETA {format_seconds(eta)}"
        r.detail.setText(txt)
        r.detail.setToolTip(r.message)

    def _refresh_running(self):
        for r in self.rows.values():
            self._refresh(r)

    def running_stage(self) -> str | None:
        for s, r in self.rows.items():
            if r.state == "running":
                return s
        return None

    def eta_text(self, stage: str) -> str:
        return self.rows[stage].detail.text()
