"""Reading inputs and writing outputs: image folders, calibration, EXIF, track files, COLMAP, PLY."""
