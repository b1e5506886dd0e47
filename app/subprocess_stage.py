"""Run a pipeline stage in a child process, so Cancel can terminate it at once.

Bundle adjustment spends its time inside pycolmap's C++ (Ceres), and the
projective refinement of uncalibrated runs in long numpy/scipy calls; neither
can be interrupted promptly from Python. The GUI runs `core.pipeline.refine`
in a spawned child instead: the child sends progress and log lines back over
a pipe, and Cancel terminates it (SIGTERM, then SIGKILL). The parent's data is
never touched by the child, so a cancelled BA leaves nothing half-written.

This module must not import Qt: the spawned child imports it to find its
target function.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
import time
import traceback

from core.errors import Cancelled, InputError, LineaError, ReconstructionError

log = logging.getLogger("app.subprocess")

_ERRORS = {"InputError": InputError, "ReconstructionError": ReconstructionError, "Cancelled": Cancelled}


class _PipeLogHandler(logging.Handler):
    def __init__(self, conn):
        super().__init__(logging.INFO)
        self.conn = conn

    def emit(self, record):
        try:
            self.conn.send(("log", record.levelno, record.name, record.getMessage()))
        except Exception:
            pass


def _child_refine(conn, inbox):
    """Child side: receive (models, options, inputs), refine, send ('progress'|'log'|'done'|'error', ...) messages."""
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    root = logging.getLogger("core")
    root.setLevel(logging.INFO)
    root.addHandler(_PipeLogHandler(conn))
    try:
        import signal

        import pycolmap  # noqa: F401  (importing it installs glog's crash handler for SIGTERM...)

        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # ...which would print a stack trace when Cancel stops us
        from core.pipeline import refine

        models, options, inputs = inbox.recv()

        def progress(stage, fraction, message=""):
            conn.send(("progress", stage, float(fraction), message))

        out, notes = refine(models, options, progress=progress, inputs=inputs)
        conn.send(("done", out, notes))
    except LineaError as e:
        conn.send(("error", type(e).__name__, str(e)))
    except Exception as e:  # report, do not die silently
        conn.send(("error", "Exception", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    finally:
        conn.close()


def refine_in_subprocess(models, options, progress=None, cancel=None, inputs=None, poll_s: float = 0.05,
                         start_timeout_s: float = 120.0):
    """`core.pipeline.refine` in a spawned child; `cancel()` terminates it within ~poll_s.

    Returns (models, notes) like `refine`. Raises Cancelled on cancel, the
    child's InputError / ReconstructionError as such, and ReconstructionError
    when the child dies without an answer.
    """
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    inbox, outbox = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_refine, args=(child, inbox), daemon=True, name="linea-bundle-adjustment")
    proc.start()  # the models go by a pipe, not as arguments: start() would block until the child had imported numpy
    child.close()
    inbox.close()
    threading.Thread(target=_send, args=(outbox, (models, options, inputs)), daemon=True, name="linea-ba-input").start()
    t0 = time.perf_counter()
    answered = False
    try:
        while True:
            if cancel is not None and cancel():
                raise Cancelled("bundle adjustment cancelled by the user")
            if parent.poll(poll_s):
                try:
                    msg = parent.recv()
                except EOFError:
                    msg = None
                if msg is None:
                    proc.join(1.0)
                    raise ReconstructionError(f"the bundle adjustment process ended unexpectedly (exit code {proc.exitcode})")
                kind = msg[0]
                if kind == "progress" and progress is not None:
                    progress(msg[1], msg[2], msg[3])
                elif kind == "log":
                    logging.getLogger(msg[2]).log(msg[1], msg[3])
                elif kind == "done":
                    answered = True
                    return msg[1], msg[2]
                elif kind == "error":
                    cls = _ERRORS.get(msg[1])
                    if cls is not None:
                        raise cls(msg[2])
                    raise ReconstructionError(f"bundle adjustment failed: {msg[2]}")
            elif not proc.is_alive():
                raise ReconstructionError(f"the bundle adjustment process ended unexpectedly (exit code {proc.exitcode})")
            elif time.perf_counter() - t0 > start_timeout_s and proc.pid is None:
                raise ReconstructionError("the bundle adjustment process did not start")
    finally:
        parent.close()
        if answered:
            proc.join(2.0)  # the child only has to exit now
        _stop(proc)


def _send(conn, payload) -> None:
    """Send the child its input; a child stopped before it read it has closed the pipe: nothing to do."""
    try:
        conn.send(payload)
    except (BrokenPipeError, OSError):
        pass
    finally:
        conn.close()


def _stop(proc, grace_s: float = 0.3) -> None:
    """Terminate the child if it still runs: SIGTERM, then SIGKILL after `grace_s`."""
    if proc.is_alive():
        proc.terminate()
        proc.join(grace_s)
    if proc.is_alive():
        proc.kill()
        proc.join(1.0)
    try:
        proc.close()
    except ValueError:
        pass
