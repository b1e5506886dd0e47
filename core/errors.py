"""Errors that reach the user as one clear line, never as a traceback, and the exit codes they end in.

The command line (`linea reconstruct`, `linea benchmark`) and the desktop
app's scripted form (`linea PATH --run --exit`) share one table:

    0    done
    2    bad input or options (InputError, and any other LineaError)
    3    the input was read but holds nothing to reconstruct (ReconstructionError)
    4    internal error: a bug; the traceback goes to a log file
    130  cancelled (Ctrl-C, Cancel)
"""

EXIT_OK, EXIT_INPUT, EXIT_RECONSTRUCTION, EXIT_INTERNAL, EXIT_CANCELLED = 0, 2, 3, 4, 130


class LineaError(Exception):
    """Base class for errors a user can act on (bad input, nothing to reconstruct)."""


class InputError(LineaError):
    """The input (folder, file, database, calibration) cannot be used as given."""


class ReconstructionError(LineaError):
    """The input was read, but it does not hold enough to reconstruct (no overlap, pure rotation...)."""


class Cancelled(LineaError):
    """The user cancelled a running stage."""
