"""The process pool that every per-image and per-pair job runs in, with progress and cancel between items,
and `run_in_processes` for the few long jobs that Cancel must stop while they run.

Workers are spawned, not forked: OpenCV and pycolmap keep thread pools that
do not survive a fork. This module imports nothing heavy, because a spawned
worker unpickles its initializer (`init_worker`) before anything else:
keeping that short keeps short the time in which a Ctrl-C (sent to the whole
process group) finds a worker still importing, without a handler, and makes
it print a traceback. After `init_worker` the worker ignores SIGINT; the
parent cancels the pool.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing.connection import wait as wait_for_messages
from typing import Callable

from .errors import Cancelled, LineaError, ReconstructionError
from .progress import StepProgress

CancelFlag = Callable[[], bool]


# workers run below the parent's priority: on a machine with as many workers as cores, the GUI thread and
# its software renderer would otherwise wait for a core behind them (a 0.42 s stall during features, 2 cores)
WORKER_NICENESS = 5


def _as_worker() -> None:
    """A child's first step: Ctrl-C is the parent's to handle (it cancels or terminates), and a lower priority."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICENESS)


def init_worker() -> None:
    _as_worker()
    import cv2

    cv2.setNumThreads(1)


_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _single_threaded_children():
    """Workers inherit the environment at spawn: one BLAS/OpenMP thread each, the pool gives the parallelism."""
    saved = {k: os.environ.get(k) for k in _ONE_THREAD}
    os.environ.update({k: "1" for k in _ONE_THREAD})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def thread_count(requested: int) -> int:
    """What a --threads value asks for: itself, or every core for 0 (the command lines' default)."""
    return requested if requested > 0 else (os.cpu_count() or 1)


def _check_cancel(cancel: CancelFlag | None):
    if cancel is not None and cancel():
        raise Cancelled("cancelled by the user")


def parallel_map(fn, args_list: list[tuple], threads: int = 1, progress: StepProgress | None = None,
                 cancel: CancelFlag | None = None, message: str = "",
                 on_result: Callable[[int, object], None] | None = None) -> list:
    """[fn(*args) for args in args_list], in a pool of `threads` processes when threads > 1.

    Results come back in input order. At most 2 * threads items are in
    flight, so memory stays bounded. `cancel()` is checked between items and
    raises Cancelled; `on_result(k, result)` sees each result as it arrives.
    Workers are spawned, so a script that calls this with threads > 1 needs
    the usual `if __name__ == "__main__":` guard (console entry points have it).
    """
    n = len(args_list)
    out: list = [None] * n
    done = 0

    def report():
        if progress is not None:
            progress(done / max(n, 1), f"{message} {done}/{n}".strip())

    if threads <= 1 or n <= 1:
        for k, args in enumerate(args_list):
            _check_cancel(cancel)
            out[k] = fn(*args)
            if on_result is not None:
                on_result(k, out[k])
            done += 1
            report()
        return out
    ctx = multiprocessing.get_context("spawn")
    with _single_threaded_children(), ProcessPoolExecutor(max_workers=threads, mp_context=ctx, initializer=init_worker) as ex:
        pending = {}
        items = iter(enumerate(args_list))
        try:
            while True:
                while len(pending) < 2 * threads:
                    nxt = next(items, None)
                    if nxt is None:
                        break
                    pending[ex.submit(fn, *nxt[1])] = nxt[0]
                if not pending:
                    break
                finished, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _check_cancel(cancel)
                for fut in finished:
                    k = pending.pop(fut)
                    out[k] = fut.result()
                    if on_result is not None:
                        on_result(k, out[k])
                    done += 1
                    report()
        except BaseException:
            for fut in pending:
                fut.cancel()
            _stop_workers(ex)
            raise
    return out


def _stop_workers(ex: ProcessPoolExecutor) -> None:
    """Shut the pool down and terminate its workers, so that its exit does not wait for the items they run.

    Cancel must stop the work within seconds: an item (one image pair's matching) can take longer than
    that on a loaded machine, where the workers also run at a lower priority. Their results are not
    wanted. Python 3.14 has `terminate_workers`; before it, the pool's own table of processes, read
    before `shutdown` clears it.
    """
    terminate = getattr(ex, "terminate_workers", None)
    if terminate is not None:
        terminate()
        return
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.terminate()


class _SendLog(logging.Handler):
    """A job's log records, sent to the parent, which logs them again under the same logger."""

    def __init__(self, conn):
        super().__init__(logging.INFO)
        self.conn = conn

    def emit(self, record):
        with contextlib.suppress(Exception):
            self.conn.send(("log", record.name, record.levelno, record.getMessage()))


def _job(conn, inbox) -> None:
    """Child side of run_in_processes: fn(*args, report) from `inbox`, and what it says, over `conn`."""
    _as_worker()
    core_log = logging.getLogger("core")
    core_log.setLevel(logging.INFO)
    core_log.addHandler(_SendLog(conn))
    try:
        import pycolmap  # noqa: F401  (glog's crash handler, installed on import, would print a trace...)

        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # ...when the parent terminates this job
        fn, args = inbox.recv()
        inbox.close()
        result = fn(*args, lambda fraction, message="": conn.send(("progress", float(fraction), message)))
        conn.send(("done", result))
    except BaseException as e:
        text = traceback.format_exc()
        try:
            conn.send(("error", e if isinstance(e, LineaError) else None, text))
        except Exception:  # an exception that does not pickle
            conn.send(("error", None, text))
    finally:
        conn.close()


def _send(conn, payload) -> None:
    """The job's function and arguments, sent from a thread of their own: a large model takes a while, and a
    job terminated before it read them has closed the pipe, which is no error."""
    with contextlib.suppress(BrokenPipeError, OSError):
        conn.send(payload)
    conn.close()


def run_in_processes(fn, args_list: list[tuple], threads: int = 1, cancel: CancelFlag | None = None,
                     on_progress: Callable[[int, float, str], None] | None = None,
                     what: str = "a worker process", labels: list[str] | None = None) -> list:
    """[fn(*args, report) for args in args_list], each call in a spawned process of its own, `threads` at once.

    For jobs of minutes (a window's whole reconstruction, a bundle
    adjustment), where parallel_map's cancel between items would come too
    late: `cancel()` is polled every 0.1 s, from the start (the arguments go
    to the child from a thread, so a large one does not hold the poll up),
    and terminates the running jobs (Cancelled), as does an error in one of
    them. Every job runs in a child, whatever `threads`, with one BLAS
    thread, so a result does not depend on how many ran beside it.
    report(fraction, message) in job k reaches on_progress(k, fraction,
    message), and the job's log records from "core" are logged here again (after `labels[k]: `, if given, so
    that a job's warning is not read as the run's own).
    A job's LineaError is raised here as itself; any other failure, or a job
    that dies without an answer, as a ReconstructionError that names `what`.
    """
    ctx = multiprocessing.get_context("spawn")
    out: list = [None] * len(args_list)
    todo = iter(enumerate(args_list))
    running: dict = {}  # the parent's end of each job's pipe -> (k, process)
    try:
        while True:
            while len(running) < max(threads, 1) and (item := next(todo, None)) is not None:
                mine, theirs = ctx.Pipe(duplex=False)
                inbox, outbox = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_job, args=(theirs, inbox), daemon=True, name=f"linea-job-{item[0]}")
                with _single_threaded_children():
                    proc.start()
                theirs.close()
                inbox.close()
                threading.Thread(target=_send, args=(outbox, (fn, item[1])), daemon=True).start()
                running[mine] = (item[0], proc)
            if not running:
                return out
            for conn in wait_for_messages(list(running), timeout=0.1):
                k, proc = running[conn]
                try:
                    msg = conn.recv()
                except EOFError:
                    proc.join(1.0)
                    raise ReconstructionError(f"{what} ended without an answer (exit code {proc.exitcode})")
                if msg[0] == "progress" and on_progress is not None:
                    on_progress(k, msg[1], msg[2])
                elif msg[0] == "log":
                    logging.getLogger(msg[1]).log(msg[2], f"{labels[k]}: {msg[3]}" if labels else msg[3])
                elif msg[0] == "done":
                    out[k] = msg[1]
                    del running[conn]
                    conn.close()
                    proc.join()
                elif msg[0] == "error":
                    raise msg[1] if msg[1] is not None else ReconstructionError(f"{what} failed:\n{msg[2]}")
            _check_cancel(cancel)
    finally:
        for conn, (_, proc) in running.items():  # cancelled, or failed: nothing of theirs is kept
            proc.terminate()
            proc.join(1.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
            conn.close()
