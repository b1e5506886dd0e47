# PyInstaller spec: a one-folder build of Linea (GUI and CLI in one executable).
#
# Build (from the repository root, in an environment where `pip install -e .[gui]` works):
#
#     pip install pyinstaller
#     pyinstaller packaging/linea.spec --noconfirm --distpath dist --workpath build/pyinstaller
#
# Result: dist/linea/linea (dist/linea/linea.exe on Windows), about 1.2 GB (VTK, Qt, OpenCV, SciPy,
# pycolmap). `dist/linea/linea` opens the window (the KITTI sample is bundled: File > Open bundled
# sample); `dist/linea/linea reconstruct FOLDER --out OUT` is the CLI.
# Smoke test without a display: `xvfb-run -a dist/linea/linea --exit` must exit 0.
#
# Notes:
# - one folder, not one file: VTK, Qt and pycolmap are large, and a one-file build would unpack
#   them to a temporary folder on every start;
# - QtWebEngine, QML/Quick and other Qt parts Linea does not use are excluded (PySide6-Essentials
#   does not ship WebEngine anyway);
# - the VTK modules pyvista loads lazily are collected explicitly (vtkmodules.all pulls in all of
#   them, which is the safe choice for pyvista's plotting back end).

import os
from pathlib import Path

from PyInstaller.utils.hooks import collect_data_files, collect_dynamic_libs, collect_submodules

ROOT = Path(SPECPATH).resolve().parent  # noqa: F821 (SPECPATH is defined by PyInstaller)

hiddenimports = (
    collect_submodules("app")
    + collect_submodules("core")
    + collect_submodules("vtkmodules", filter=lambda name: not name.startswith("vtkmodules.test"))
    + collect_submodules("pyvista", filter=lambda name: ".examples" not in name and ".ext" not in name)
    + ["pyvistaqt", "pycolmap", "scipy.sparse.csgraph", "scipy.optimize", "scipy.spatial", "PIL.Image",
       "cv2", "PySide6.QtSvg", "PySide6.QtOpenGLWidgets"]
)

datas = (
    collect_data_files("pyvista", excludes=["**/examples/**"])
    + collect_data_files("pycolmap")
    + [(str(ROOT / "resources" / "samples" / "kitti06"), "resources/samples/kitti06"),
       (str(ROOT / "resources" / "icons"), "resources/icons")]
)

binaries = collect_dynamic_libs("pycolmap") + collect_dynamic_libs("vtkmodules")

excludes = [
    "tkinter", "IPython",  # (matplotlib stays: pyvista's colour tables import it) "jupyter", "notebook", "pytest", "hypothesis",
    "PySide6.QtWebEngineCore", "PySide6.QtWebEngineWidgets", "PySide6.QtQml", "PySide6.QtQuick",
    "PySide6.QtQuickWidgets", "PySide6.QtQuick3D", "PySide6.Qt3DCore", "PySide6.QtMultimedia",
    "PySide6.QtDesigner", "PySide6.QtPdf", "PySide6.QtCharts", "PySide6.QtDataVisualization",
    "PyQt5", "PyQt6", "PySide2",
]

a = Analysis(  # noqa: F821
    [str(ROOT / "packaging" / "linea_launcher.py")],
    pathex=[str(ROOT)],
    binaries=binaries,
    datas=datas,
    hiddenimports=hiddenimports,
    excludes=excludes,
    noarchive=False,
)
pyz = PYZ(a.pure)  # noqa: F821

# PyInstaller embeds an icon only on Windows (.ico) and macOS (.icns); Linux uses the desktop entry's
icon = ROOT / "resources" / "icons" / ("linea.ico" if os.name == "nt" else "linea.icns")
exe = EXE(  # noqa: F821
    pyz,
    a.scripts,
    [],
    exclude_binaries=True,
    name="linea",
    console=True,  # the same executable is the CLI (`linea reconstruct ...`); the GUI opens its window
    icon=str(icon) if icon.exists() else None,
    upx=False,
)
coll = COLLECT(exe, a.binaries, a.datas, strip=False, upx=False, name="linea")  # noqa: F821
