"""A batch of small independent matrix problems split over threads, with bitwise the same result.

numpy's linalg and matmul loops release the GIL, and each matrix of a batch
is solved on its own, so the halves of a batch run on two cores and give
exactly the result of the whole. The ADMM's projection (a 9x9 eigh per
triplet and iteration) is most of its time: on Sphinx's 2536 triplets one
call took 16.2 ms on one thread and 10.7 ms on two of this machine's cores.
The triangulations' 4x4 eigh and SVD per point: 54 and 97 ms on one thread
for 40000 points, 29 and 50 ms on two.
`set_threads` follows the command line's `--threads`; below `MIN_CHUNK`
matrices per thread the handover costs more than it saves.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np

MIN_CHUNK = 128  # matrices per thread, at least

_threads = os.cpu_count() or 1
_pool: ThreadPoolExecutor | None = None
_lock = threading.Lock()


def set_threads(n: int) -> None:
    """The threads that `split_map` may use (1: none beside the caller's)."""
    global _threads, _pool
    with _lock:
        n = max(int(n), 1)
        if n != _threads and _pool is not None:
            _pool.shutdown(wait=False)
            _pool = None
        _threads = n


def threads() -> int:
    return _threads


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max(_threads - 1, 1), thread_name_prefix="linea-batch")  # and the caller
        return _pool


def split_map(fn: Callable[[np.ndarray], np.ndarray], Z: np.ndarray) -> np.ndarray:
    """fn(Z) for a function that treats each Z[k] on its own, computed in chunks on up to `threads()` threads."""
    parts = min(_threads, len(Z) // MIN_CHUNK)
    if parts < 2:
        return fn(Z)
    chunks = np.array_split(Z, parts)
    futures = [_executor().submit(fn, c) for c in chunks[1:]]
    first = fn(chunks[0])  # the caller's thread takes a share too
    return np.concatenate([first] + [f.result() for f in futures])
