"""The one selection every view shares: a camera, a triplet, or neither.

Views never talk to each other. A click in any view calls `select_camera` or
`select_triplet` here, and every view redraws its highlight from the
`changed` signal. Setting the value that is already selected emits nothing,
so a view that updates the model from its own redraw cannot loop.
"""

from __future__ import annotations

from PySide6.QtCore import QObject, Signal


class Selection(QObject):
    """Selected camera (image index) and triplet (index into the cover's triplet list)."""

    changed = Signal()

    def __init__(self, parent=None):
        super().__init__(parent)
        self._camera: int | None = None
        self._triplet: int | None = None
        self.source: str = ""  # which view set it last (for tests and the status bar)

    @property
    def camera(self) -> int | None:
        return self._camera

    @property
    def triplet(self) -> int | None:
        return self._triplet

    def select_camera(self, camera: int | None, source: str = "") -> None:
        """Select an image; a camera selection clears the triplet selection."""
        camera = None if camera is None else int(camera)
        if camera == self._camera and self._triplet is None:
            return
        self._camera, self._triplet, self.source = camera, None, source
        self.changed.emit()

    def select_triplet(self, triplet: int | None, source: str = "") -> None:
        """Select a triplet; its three cameras become the 'related' cameras in the other views."""
        triplet = None if triplet is None else int(triplet)
        if triplet == self._triplet and self._camera is None:
            return
        self._camera, self._triplet, self.source = None, triplet, source
        self.changed.emit()

    def clear(self) -> None:
        if self._camera is None and self._triplet is None:
            return
        self._camera = self._triplet = None
        self.source = ""
        self.changed.emit()
