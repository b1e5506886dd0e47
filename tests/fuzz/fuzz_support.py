"""What the reader fuzz harnesses share: how many examples, a watchdog, and the InputError contract.

CI runs each harness with a few dozen examples (the whole folder in well under
40 s on two cores). A long campaign sets LINEA_FUZZ_EXAMPLES:

    LINEA_FUZZ_EXAMPLES=5000 python -m pytest tests/fuzz -q -p no:cacheprovider

Hypothesis keeps every failing input in .hypothesis/ (git-ignored) and replays
it first on the next run; `print_blob` prints a @reproduce_failure line too.
A uniquely named module (not conftest): the test folders have no __init__.py.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import tempfile
import threading
from datetime import timedelta
from pathlib import Path

from hypothesis import HealthCheck, event, settings

from core.errors import InputError

CI_EXAMPLES = 60
EXAMPLES = int(os.environ.get("LINEA_FUZZ_EXAMPLES", CI_EXAMPLES))
LONG_RUN = EXAMPLES > CI_EXAMPLES
HANG_SECONDS = 30  # a reader call on these small inputs takes milliseconds; this long is a hang


def fuzz_settings(examples_scale: float = 1.0, deadline_s: float = 5.0) -> settings:
    """Hypothesis settings of one harness: EXAMPLES x scale examples, a generous per-example deadline.

    The deadline flags inputs that are merely slow (a loaded 2-core machine can
    stall a few hundred ms, so it is seconds, not the default 200 ms); a real
    hang is stopped by `watchdog`, which hypothesis' deadline cannot do.
    """
    return settings(
        max_examples=max(1, int(EXAMPLES * examples_scale)),
        deadline=timedelta(seconds=deadline_s),
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much,
                               HealthCheck.large_base_example],
        print_blob=True,
    )


class Hang(Exception):
    """A reader call ran past HANG_SECONDS."""


@contextlib.contextmanager
def watchdog(seconds: float = HANG_SECONDS):
    """Raise Hang in the main thread when the block runs longer than `seconds` (SIGALRM, POSIX only)."""
    if not hasattr(signal, "setitimer") or threading.current_thread() is not threading.main_thread():
        yield
        return

    def fire(signum, frame):
        raise Hang(f"reader still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@contextlib.contextmanager
def scratch():
    """A fresh folder per example (hypothesis and pytest's function-scoped tmp_path do not mix)."""
    with tempfile.TemporaryDirectory(prefix="linea-fuzz-") as d:
        yield Path(d)


def folder_state(folder: Path) -> dict:
    """Relative name -> bytes of every file under `folder`: a reader must leave its input as it found it."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def call_reader(fn, path: Path, *args, **kwargs):
    """fn(path, ...) under the watchdog: its result, or None when it raised a proper InputError.

    Any other exception propagates and fails the example. The InputError
    must be one line (the CLI prints it after "linea: error: ") and name
    the file, so the user knows which input is wrong.
    """
    try:
        with watchdog():
            result = fn(path, *args, **kwargs)
    except InputError as e:
        msg = str(e)
        assert msg and "\n" not in msg and "\r" not in msg, f"InputError is not one line: {msg!r}"
        assert str(path) in msg or path.name in msg, f"InputError does not name the file {path.name!r}: {msg!r}"
        event("InputError: " + _kind_of(msg, path))
        return None
    event("read")
    return result


def _kind_of(msg: str, path: Path) -> str:
    """The message without the path, numbers and quoted details: one statistics bucket per kind of error."""
    msg = msg.replace(str(path), "").lstrip(": ")
    msg = re.sub(r"\(.*", "", msg)  # details from scipy / sqlite / pycolmap
    msg = re.sub(r"'[^']*'|\[[^]]*\]", "'…'", msg)
    return re.sub(r"[-+]?\d[\d.e+-]*", "#", msg)[:70]
