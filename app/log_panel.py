"""The log panel: core's (and the app's) log lines, live, with warnings highlighted.

`QtLogHandler` is a `logging.Handler` that may be called from any thread
(worker threads, the BA subprocess forwarder). It only emits a Qt signal;
Qt queues the signal to the GUI thread, where the panel appends the line.
So logging never touches a widget from a worker thread.
"""

from __future__ import annotations

import html
import logging
import time

from PySide6.QtCore import QObject, Signal
from PySide6.QtWidgets import (QCheckBox, QComboBox, QHBoxLayout, QLabel, QPlainTextEdit, QPushButton, QVBoxLayout,
                               QWidget)

from . import style

LOGGERS = ("core", "app", "py.warnings")


class _Bridge(QObject):
    record = Signal(int, str, str, float)  # level, logger name, message, time


class QtLogHandler(logging.Handler):
    """Forwards log records to the GUI thread through a queued signal."""

    def __init__(self, level=logging.DEBUG):
        super().__init__(level)
        self.bridge = _Bridge()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = record.getMessage()
            if record.exc_info and record.levelno >= logging.ERROR:
                msg += f" ({record.exc_info[1]})"
            self.bridge.record.emit(record.levelno, record.name, msg, record.created)
        except Exception:  # a log line must never take the app down
            self.handleError(record)


class LogPanel(QWidget):
    """Read-only, colour-coded log with a level filter; counts warnings and errors."""

    MAX_LINES = 5000

    def __init__(self, parent=None):
        super().__init__(parent)
        self.text = QPlainTextEdit(readOnly=True)
        self.text.setMaximumBlockCount(self.MAX_LINES)
        self.text.setObjectName("logText")
        self.text.setStyleSheet(f"QPlainTextEdit#logText {{ background: {style.BACKGROUND}; border: none;"
                                " font-family: 'DejaVu Sans Mono', monospace; font-size: 9pt; }")
        self.level = QComboBox()
        self.level.addItems(["Debug", "Info", "Warning", "Error"])
        self.level.setCurrentIndex(1)
        self.level.setToolTip("Show log lines at this level and above")
        self.follow = QCheckBox("Follow")
        self.follow.setChecked(True)
        self.follow.setToolTip("Scroll to the newest line as lines arrive")
        self.counts = QLabel()
        self.counts.setObjectName("muted")
        clear = QPushButton("Clear")
        clear.setToolTip("Remove every line from the log panel")
        clear.clicked.connect(self.clear)
        bar = QHBoxLayout()
        bar.setContentsMargins(6, 2, 6, 2)
        title = QLabel("Log")
        title.setObjectName("stageName")
        bar.addWidget(title)
        bar.addSpacing(8)
        bar.addWidget(self.counts)
        bar.addStretch(1)
        bar.addWidget(self.follow)
        bar.addWidget(self.level)
        bar.addWidget(clear)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.setSpacing(0)
        lay.addLayout(bar)
        lay.addWidget(self.text)
        self.lines: list[tuple[int, str, str, float]] = []
        self.n_warnings = self.n_errors = 0
        self.level.currentIndexChanged.connect(self._refilter)
        self._update_counts()

    # ------------------------------------------------------------------
    def append(self, level: int, name: str, message: str, created: float | None = None) -> None:
        created = time.time() if created is None else created
        self.lines.append((level, name, message, created))
        del self.lines[:-self.MAX_LINES]
        if level >= logging.ERROR:
            self.n_errors += 1
        elif level >= logging.WARNING:
            self.n_warnings += 1
        self._update_counts()
        if level >= self._min_level():
            self._show(level, name, message, created)

    def clear(self) -> None:
        self.lines.clear()
        self.text.clear()
        self.reset_counts()

    def reset_counts(self) -> None:
        """Count warnings and errors from now on (a new input), keeping the lines."""
        self.n_warnings = self.n_errors = 0
        self._update_counts()

    def install(self, handler: QtLogHandler | None = None) -> QtLogHandler:
        """Attach a handler to Linea's loggers and connect it to this panel."""
        handler = handler or QtLogHandler()
        handler.bridge.record.connect(self.append)
        logging.captureWarnings(True)
        for name in LOGGERS:
            lg = logging.getLogger(name)
            lg.addHandler(handler)
            want = logging.DEBUG if name == "app" else logging.INFO  # the panel's Debug filter shows app details
            if lg.level == logging.NOTSET or lg.level > want:
                lg.setLevel(want)
        return handler

    @staticmethod
    def uninstall(handler: QtLogHandler) -> None:
        for name in LOGGERS:
            logging.getLogger(name).removeHandler(handler)

    def plain_text(self) -> str:
        return self.text.toPlainText()

    # ------------------------------------------------------------------
    def _min_level(self) -> int:
        return (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR)[self.level.currentIndex()]

    def _show(self, level, name, message, created):
        stamp = time.strftime("%H:%M:%S", time.localtime(created))
        if level >= logging.ERROR:
            color, tag, bg = style.ERROR, "ERROR", "rgba(255,92,92,0.16)"
        elif level >= logging.WARNING:
            color, tag, bg = style.WARNING, "WARN ", "rgba(255,176,32,0.14)"
        elif level >= logging.INFO:
            color, tag, bg = style.TEXT, "info ", None
        else:
            color, tag, bg = style.MUTED, "debug", None
        short = name.split(".")[-1] if name.startswith("core.") else name
        style_bg = f"background-color:{bg};" if bg else ""
        self.text.appendHtml(
            f'<span style="color:{style.MUTED}">{stamp}</span> '
            f'<span style="color:{color};{style_bg}font-weight:{"600" if bg else "400"}">{tag}</span> '
            f'<span style="color:{style.MUTED}">{html.escape(short)}</span> '
            f'<span style="color:{color};{style_bg}">{html.escape(message)}</span>')
        if self.follow.isChecked():
            sb = self.text.verticalScrollBar()
            sb.setValue(sb.maximum())

    def _refilter(self):
        self.text.clear()
        lo = self._min_level()
        for rec in self.lines:
            if rec[0] >= lo:
                self._show(*rec)

    def _update_counts(self):
        parts = []
        if self.n_warnings:
            parts.append(f'<span style="color:{style.WARNING}">{self.n_warnings} warning{"s" * (self.n_warnings != 1)}</span>')
        if self.n_errors:
            parts.append(f'<span style="color:{style.ERROR}">{self.n_errors} error{"s" * (self.n_errors != 1)}</span>')
        self.counts.setText(" · ".join(parts))
