"""The frame around each view: a header with title, legend, tools and a maximise button.

Views are ordinary widgets; `ViewPanel` gives them a consistent header so
the three side-by-side views read as one application, and emits
`maximise_toggled` so the main window can show one view alone.
"""

from __future__ import annotations

from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QColor
from PySide6.QtWidgets import QFrame, QHBoxLayout, QLabel, QSizePolicy, QToolButton, QVBoxLayout, QWidget

from .. import style
from ..icons import qicon


def legend_label(items: list[tuple[str, str, str]]) -> QLabel:
    """A compact legend: [(shape 'dot'|'diamond'|'line'|'ring', colour, text)]."""
    parts = []
    for shape, color, text in items:
        glyph = {"dot": "●", "diamond": "◆", "line": "━", "ring": "◯", "faded": "●"}[shape]
        c = QColor(color)
        if shape == "faded":
            c.setAlpha(110)
        parts.append(f'<span style="color:rgba({c.red()},{c.green()},{c.blue()},{c.alpha()})">{glyph}</span>'
                     f'&nbsp;<span style="color:{style.MUTED}">{text}</span>')
    lab = QLabel("&nbsp;&nbsp; ".join(parts))  # the plain space lets a narrow view wrap between items
    lab.setTextFormat(Qt.RichText)
    lab.setWordWrap(True)
    return lab


def compact(combo, chars: int) -> None:
    """A combo box as wide as `chars` characters (longer items are elided; its list shows them whole)."""
    combo.setMinimumContentsLength(chars)
    combo.setSizeAdjustPolicy(combo.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon)
    combo.setMinimumWidth(combo.sizeHint().width())  # Qt's minimum size hint ignores that policy


class ViewPanel(QFrame):
    """Header (title, subtitle, legend, tools, maximise) over a content widget."""

    maximise_toggled = Signal(bool)

    def __init__(self, title: str, content: QWidget, legend: QLabel | None = None, tools: list[QWidget] = (),
                 parent=None):
        super().__init__(parent)
        self.content = content
        self.setObjectName("viewPanel")
        header = QFrame()
        header.setObjectName("viewHeader")
        self.title = QLabel(title)
        self.title.setObjectName("viewTitle")
        self.title.setSizePolicy(QSizePolicy.Fixed, QSizePolicy.Preferred)  # the tools shrink first
        self.subtitle = QLabel("")
        self.subtitle.setObjectName("viewSubtitle")
        self.subtitle.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        self.subtitle.setWordWrap(True)  # a narrow view (three side by side at 1280 px) wraps its summary, not cuts it
        self.max_button = QToolButton()
        self.max_button.setCheckable(True)
        self.max_button.setIcon(qicon("maximise"))
        self.max_button.setToolTip(f"Show the {title.lower()} alone (double-click the header does the same)")
        self.max_button.setAutoRaise(True)
        self.max_button.toggled.connect(self._toggled)
        top = QHBoxLayout()
        top.setContentsMargins(0, 0, 0, 0)
        top.setSpacing(3)
        top.addWidget(self.title)
        top.addStretch(1)
        for t in tools:
            top.addWidget(t)
        top.addWidget(self.max_button)
        hl = QVBoxLayout(header)
        hl.setContentsMargins(10, 5, 6, 5)
        hl.setSpacing(2)
        hl.addLayout(top)
        hl.addWidget(self.subtitle)
        self.legend = legend
        if legend is not None:
            hl.addWidget(legend)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.setSpacing(0)
        lay.addWidget(header)
        lay.addWidget(content, 1)
        self.header = header
        for t in tools:  # compact header tools, so three views fit side by side on a laptop screen
            if hasattr(t, "setMinimumContentsLength"):
                compact(t, 5)
        header.mouseDoubleClickEvent = lambda e: self.max_button.toggle()

    def _toggled(self, on: bool):
        self.max_button.setIcon(qicon("restore" if on else "maximise"))
        self.maximise_toggled.emit(on)

    def set_subtitle(self, text: str) -> None:
        self.subtitle.setText(text)
        self.subtitle.setToolTip(text)
