"""The application's icons, as SVG source in Python.

Kept in a module (not data files) so a plain `pip install` always carries
them. `python -m app.icons resources/icons` writes the same SVGs, plus PNG
renders of the application icon, for the desktop entry and PyInstaller.
"""

from __future__ import annotations

import sys
from pathlib import Path

STROKE = "#e3e5e8"

# The application icon: three cameras on one line (a collinear triplet) and
# the virtual camera that makes it solvable, off the line.
APP_ICON = """<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 256 256">
  <defs>
    <linearGradient id="bg" x1="0" y1="0" x2="1" y2="1">
      <stop offset="0" stop-color="#23324d"/><stop offset="1" stop-color="#121722"/>
    </linearGradient>
  </defs>
  <rect x="8" y="8" width="240" height="240" rx="52" fill="url(#bg)"/>
  <path d="M128 62 L 62 178 M128 62 L 128 178 M128 62 L 194 178" stroke="#c77dff" stroke-width="7"
        stroke-dasharray="4 12" stroke-linecap="round" fill="none" opacity="0.9"/>
  <line x1="34" y1="178" x2="222" y2="178" stroke="#4da3ff" stroke-width="10" stroke-linecap="round"/>
  <circle cx="62" cy="178" r="20" fill="#ff9f1c"/>
  <circle cx="128" cy="178" r="20" fill="#ff9f1c"/>
  <circle cx="194" cy="178" r="20" fill="#ff9f1c"/>
  <path d="M128 34 L 152 62 L 128 90 L 104 62 Z" fill="#c77dff"/>
</svg>
"""

_TOOL = {
    "open-folder": '<path d="M3 7a2 2 0 0 1 2-2h4l2 2h8a2 2 0 0 1 2 2v8a2 2 0 0 1-2 2H5a2 2 0 0 1-2-2z"/>',
    "open-file": '<path d="M6 3h8l5 5v12a1 1 0 0 1-1 1H6a1 1 0 0 1-1-1V4a1 1 0 0 1 1-1z"/><path d="M14 3v5h5"/>',
    "run": '<path d="M7 4.5v15l12.5-7.5z" fill="{c}"/>',
    "stop": '<rect x="6" y="6" width="12" height="12" rx="2" fill="{c}"/>',
    "save": '<path d="M5 4h11l3 3v12a1 1 0 0 1-1 1H6a1 1 0 0 1-1-1z"/><path d="M8 4v5h7V4M8 20v-6h8v6"/>',
    "export": '<path d="M12 15V3M7 8l5-5 5 5"/><path d="M4 14v5a1 1 0 0 0 1 1h14a1 1 0 0 0 1-1v-5"/>',
    "reset-view": '<path d="M4 12a8 8 0 1 0 2.3-5.7"/><path d="M4 4v4h4"/>',
    "maximise": '<path d="M4 9V4h5M20 9V4h-5M4 15v5h5M20 15v5h-5"/>',
    "restore": '<path d="M9 4v5H4M15 4v5h5M9 20v-5H4M15 20v-5h5"/>',
    "fit": '<rect x="4" y="4" width="16" height="16" rx="2"/><path d="M9 12h6M12 9v6"/>',
    "camera": '<path d="M4 8h3l2-3h6l2 3h3v11H4z"/><circle cx="12" cy="13" r="3.5"/>',
    "sample": '<path d="M4 18l5-7 4 5 3-4 4 6z"/><circle cx="8" cy="7" r="2"/>',
}


def tool_svg(name: str, color: str = STROKE) -> str:
    body = _TOOL[name].replace("{c}", color)
    return (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 24 24" fill="none" stroke="{color}" '
            f'stroke-width="1.8" stroke-linecap="round" stroke-linejoin="round">{body}</svg>')


def qicon(name: str, color: str = STROKE):
    """A QIcon from the SVG source (rendered by QtSvg at any size)."""
    from PySide6.QtCore import QByteArray, QSize
    from PySide6.QtGui import QIcon, QImage, QPainter, QPixmap
    from PySide6.QtSvg import QSvgRenderer

    svg = APP_ICON if name == "app" else tool_svg(name, color)
    renderer = QSvgRenderer(QByteArray(svg.encode()))
    icon = QIcon()
    for size in (16, 24, 32, 48, 64, 128, 256):
        img = QImage(QSize(size, size), QImage.Format_ARGB32_Premultiplied)
        img.fill(0)
        p = QPainter(img)
        renderer.render(p)
        p.end()
        icon.addPixmap(QPixmap.fromImage(img))
    return icon


def write_icons(folder: str | Path) -> list[Path]:
    """linea.svg, linea-{48,128,256}.png, hicolor/<size>/apps/linea.png and the toolbar SVGs into `folder`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = [folder / "linea.svg"]
    out[0].write_text(APP_ICON)
    for name in _TOOL:
        p = folder / f"{name}.svg"
        p.write_text(tool_svg(name))
        out.append(p)
    from PySide6.QtGui import QGuiApplication

    app = QGuiApplication.instance() or QGuiApplication(["linea-icons"])
    icon = qicon("app")
    for size in (48, 128, 256):
        p = folder / f"linea-{size}.png"
        icon.pixmap(size, size).save(str(p))
        out.append(p)
        # the icon-theme layout (hicolor/<size>/apps/linea.png) that pip's data-files install as is
        t = folder / "hicolor" / f"{size}x{size}" / "apps" / "linea.png"
        t.parent.mkdir(parents=True, exist_ok=True)
        icon.pixmap(size, size).save(str(t))
        out.append(t)
    del app
    return out


if __name__ == "__main__":
    for p in write_icons(sys.argv[1] if len(sys.argv) > 1 else "resources/icons"):
        print(p)
