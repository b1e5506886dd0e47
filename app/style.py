"""One palette for the whole application, so a role has the same colour in every view.

A camera in a collinear triplet is orange in the viewing graph, the triplet
cover and the 3D scene alike; virtual cameras are violet diamonds
everywhere; the selection is yellow everywhere. Plain hex strings, so the
pyvista scene (which takes no QColor) shares them.
"""

from __future__ import annotations

ROLE = {
    "normal": "#4da3ff",  # a registered camera in general position
    "collinear": "#ff9f1c",  # in a kept collinear triplet
    "virtual": "#c77dff",  # a virtual camera (paper section 4.2)
    "unregistered": "#6b7079",
    "dropped": "#4a4e57",  # a triplet considered but not in the cover
    "selected": "#ffe14d",
    "related": "#3ee6c1",  # the cameras of the selected triplet
    "path": "#e8eaed",
    "inlier": "#3ddc84",
    "outlier": "#ff5c5c",
    "epipole_1": "#ff4fd8",
    "epipole_2": "#00d1ff",
}

BACKGROUND = "#17191d"  # graph and 3D canvases
PANEL = "#1f2126"
SURFACE = "#2a2d33"
BORDER = "#363a42"
TEXT = "#e3e5e8"
MUTED = "#9aa0a6"
ACCENT = "#4c8dff"
WARNING = "#ffb020"
ERROR = "#ff5c5c"


def edge_color(t: float) -> str:
    """Colour of a viewing-graph edge for t in [0, 1] (relative inlier count): dim slate to bright teal."""
    t = min(max(float(t), 0.0), 1.0)
    lo, hi = (0x44, 0x4f, 0x63), (0x3e, 0xe6, 0xc1)
    c = [round(a + (b - a) * t) for a, b in zip(lo, hi)]
    return "#%02x%02x%02x" % tuple(c)


STYLESHEET = f"""
QMainWindow, QDialog {{ background: {PANEL}; }}
QWidget {{ color: {TEXT}; font-size: 10pt; }}
QToolTip {{ background: {SURFACE}; color: {TEXT}; border: 1px solid {BORDER}; padding: 4px; }}
QToolBar {{ background: {PANEL}; border: none; border-bottom: 1px solid {BORDER}; spacing: 4px; padding: 4px; }}
QToolBar QToolButton {{ padding: 4px 8px; border-radius: 6px; }}
QToolBar QToolButton:hover {{ background: {SURFACE}; }}
QToolBar QToolButton:disabled {{ color: {MUTED}; }}
QToolButton#runButton {{ background: {ACCENT}; color: white; font-weight: 600; }}
QToolButton#runButton:disabled {{ background: {SURFACE}; color: {MUTED}; }}
QMenuBar {{ background: {PANEL}; }}
QMenuBar::item:selected, QMenu::item:selected {{ background: {ACCENT}; color: white; }}
QMenu {{ background: {SURFACE}; border: 1px solid {BORDER}; }}
QStatusBar {{ background: {PANEL}; border-top: 1px solid {BORDER}; color: {MUTED}; }}
QGroupBox {{ border: 1px solid {BORDER}; border-radius: 8px; margin-top: 14px; padding: 8px 6px 6px 6px; }}
QGroupBox::title {{ subcontrol-origin: margin; left: 10px; padding: 0 4px; color: {MUTED};
                   font-weight: 600; text-transform: uppercase; }}
QLineEdit, QSpinBox, QDoubleSpinBox, QComboBox, QPlainTextEdit, QTextBrowser {{
    background: {SURFACE}; border: 1px solid {BORDER}; border-radius: 5px; padding: 3px 5px;
    selection-background-color: {ACCENT}; }}
QComboBox QAbstractItemView {{ background: {SURFACE}; selection-background-color: {ACCENT}; }}
QLineEdit:focus, QSpinBox:focus, QDoubleSpinBox:focus, QComboBox:focus {{ border-color: {ACCENT}; }}
QPushButton {{ background: {SURFACE}; border: 1px solid {BORDER}; border-radius: 5px; padding: 4px 12px; }}
QPushButton:hover {{ border-color: {ACCENT}; }}
QPushButton:checked {{ background: {ACCENT}; color: white; border-color: {ACCENT}; }}
QPushButton:disabled {{ color: {MUTED}; }}
QProgressBar {{ background: {SURFACE}; border: none; border-radius: 3px; height: 6px; max-height: 6px; }}
QProgressBar::chunk {{ background: {ACCENT}; border-radius: 3px; }}
QProgressBar[state="done"]::chunk {{ background: #3ddc84; }}
QProgressBar[state="failed"]::chunk {{ background: {ERROR}; }}
QProgressBar[state="cancelled"]::chunk {{ background: {MUTED}; }}
QSplitter::handle {{ background: {BORDER}; }}
QSplitter::handle:horizontal {{ width: 3px; }}
QSplitter::handle:vertical {{ height: 3px; }}
QDockWidget {{ titlebar-close-icon: none; }}
QDockWidget::title {{ background: {PANEL}; padding: 6px; color: {MUTED}; font-weight: 600; }}
QScrollArea {{ border: none; }}
QFrame#viewHeader {{ background: {PANEL}; border-bottom: 1px solid {BORDER}; }}
QLabel#viewTitle {{ font-weight: 600; font-size: 10.5pt; }}
QLabel#viewSubtitle, QLabel#muted {{ color: {MUTED}; }}
QLabel#stageName {{ font-weight: 600; }}
QLabel#dropHint {{ color: {MUTED}; font-size: 12pt; }}
QCheckBox::indicator {{ width: 15px; height: 15px; }}
QPushButton#chip {{ padding: 2px 7px; border-radius: 10px; font-size: 9pt; }}
QTabBar::tab {{ background: {PANEL}; padding: 5px 12px; border: none; color: {MUTED}; }}
QTabBar::tab:selected {{ color: {TEXT}; border-bottom: 2px solid {ACCENT}; }}
QTabWidget::pane {{ border: none; }}
"""


def apply_theme(app) -> None:
    """Fusion with a dark palette and the stylesheet above."""
    from PySide6.QtGui import QColor, QPalette

    app.setStyle("Fusion")
    pal = QPalette()
    roles = {
        QPalette.Window: PANEL, QPalette.WindowText: TEXT, QPalette.Base: SURFACE, QPalette.AlternateBase: PANEL,
        QPalette.ToolTipBase: SURFACE, QPalette.ToolTipText: TEXT, QPalette.Text: TEXT, QPalette.Button: SURFACE,
        QPalette.ButtonText: TEXT, QPalette.Highlight: ACCENT, QPalette.HighlightedText: "#ffffff",
        QPalette.PlaceholderText: MUTED, QPalette.Link: ACCENT,
    }
    for role, color in roles.items():
        pal.setColor(role, QColor(color))
    for role in (QPalette.WindowText, QPalette.Text, QPalette.ButtonText):
        pal.setColor(QPalette.Disabled, role, QColor(MUTED))
    app.setPalette(pal)
    app.setStyleSheet(STYLESHEET)
