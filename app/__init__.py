"""Linea's desktop application (PySide6, with pyvista through pyvistaqt for 3D)."""
