"""A folder to write into: an existing one, or a new one typed by name.

Qt's folder dialog only returns folders that exist ("Directory not found"),
and greys its button out for a name it does not know yet, so a user would
have to make the folder elsewhere first. This dialog accepts any path that
is not a file; the caller creates it (with its parents) when it writes, so
a cancelled or failed save leaves nothing behind. A typed path that ends in
a separator opens that folder, as in a shell, instead of choosing it.
"""

from __future__ import annotations

import os
from pathlib import Path

from PySide6.QtWidgets import QDialog, QDialogButtonBox, QFileDialog, QLineEdit


class OutputFolderDialog(QFileDialog):
    def __init__(self, parent, title: str, start: str | Path | None = None):
        super().__init__(parent, title, str(start or Path.home()))
        self.setFileMode(QFileDialog.FileMode.Directory)
        self.setOption(QFileDialog.Option.ShowDirsOnly)
        self.setOption(QFileDialog.Option.DontUseNativeDialog)  # a native dialog would not call accept() below
        self.setLabelText(QFileDialog.DialogLabel.Accept, "Choose")
        self.chosen: Path | None = None
        self._edit = self.findChild(QLineEdit, "fileNameEdit")
        self._button = self.findChild(QDialogButtonBox).button(QDialogButtonBox.StandardButton.Open)
        # Qt re-checks its button on each of these; connected after Qt's own slots, this runs last
        self._edit.textChanged.connect(self._enable_choose)
        self.directoryEntered.connect(self._enable_choose)
        self.currentChanged.connect(self._enable_choose)

    def typed_path(self) -> Path:
        """The folder the dialog would choose now: the typed path, relative to the folder shown."""
        text = os.path.expanduser(self._edit.text().strip())
        return Path(os.path.normpath(os.path.join(self.directory().absolutePath(), text)))

    def _enable_choose(self, *_):
        if self._button is not None:
            self._button.setEnabled(not self.typed_path().is_file())

    def accept(self):
        text, path = self._edit.text().strip(), self.typed_path()
        if text.endswith(("/", os.sep)) and path.is_dir():
            self.setDirectory(str(path))
            self._edit.clear()
            return
        if path.is_file():
            return super().accept()  # Qt's own refusal
        self.chosen = path
        QDialog.accept(self)  # not QFileDialog's, which refuses folders that do not exist yet


def choose_output_folder(parent, title: str, start: str | Path | None = None) -> Path | None:
    """The folder the user chose or typed (it may not exist yet), or None if they cancelled."""
    dialog = OutputFolderDialog(parent, title, start)
    return dialog.chosen if dialog.exec() == QDialog.DialogCode.Accepted else None
