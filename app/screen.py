"""Window sizes that fit the screen a window opens on.

Each window has a preferred size (the main window 1600x1000, the triplet
inspector 1280x860). On a smaller screen, a laptop's 1280x800 say, a window
of that size would run off its edges, so it opens within the screen's
available area, with room for the window frame.
"""

from __future__ import annotations

from PySide6.QtGui import QGuiApplication

SHRINK = 0.95  # of the available area, when the window must shrink: room for the title bar and borders


def fit_to_screen(window, width: int, height: int) -> tuple[int, int]:
    """Resize `window` to (width, height), or less where its screen is smaller; returns the size used."""
    screen = window.screen() or QGuiApplication.primaryScreen()
    if screen is not None:
        area = screen.availableGeometry()
        if width > area.width():
            width = int(area.width() * SHRINK)
        if height > area.height():
            height = int(area.height() * SHRINK)
    window.resize(width, height)
    return width, height
