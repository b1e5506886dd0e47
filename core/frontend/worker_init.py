"""The front end's pool worker set-up, in a module that imports nothing heavy.

A spawned worker unpickles its initializer before anything else, so keeping
this module light keeps short the time in which a Ctrl-C (sent to the whole
process group) finds a worker still importing, without a handler, and makes it
print a traceback. After this runs the worker ignores SIGINT; the parent
cancels the pool.
"""

import signal


def init_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import cv2

    cv2.setNumThreads(1)
