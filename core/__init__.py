"""Linea's solver: bifocal tensor averaging for collinear and general camera layouts.

`core` depends on numpy, scipy, OpenCV and pycolmap only. It never imports Qt.
"""

__version__ = "0.1.0"
