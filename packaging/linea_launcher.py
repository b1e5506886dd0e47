"""Entry script for the frozen (PyInstaller) build: `linea` as in a pip install, GUI and CLI alike.

`multiprocessing.freeze_support()` must run first: the front end's process
pool and the bundle-adjustment child are spawned, and in a frozen app a
spawned child re-runs this executable, which must then act as the child.
"""

import multiprocessing
import sys

if __name__ == "__main__":
    multiprocessing.freeze_support()
    from app.entry import main

    sys.exit(main())
