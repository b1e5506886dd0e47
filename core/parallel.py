"""The process pool that every per-image and per-pair job runs in, with progress and cancel between items.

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
import multiprocessing
import os
import signal
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable

from .errors import Cancelled
from .progress import StepProgress

CancelFlag = Callable[[], bool]


def init_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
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
            ex.shutdown(wait=False, cancel_futures=True)
            raise
    return out
