"""Errors that reach the user as one clear line, never as a traceback."""


class LineaError(Exception):
    """Base class for errors a user can act on (bad input, nothing to reconstruct)."""


class InputError(LineaError):
    """The input (folder, file, database, calibration) cannot be used as given."""


class ReconstructionError(LineaError):
    """The input was read, but it does not hold enough to reconstruct (no overlap, pure rotation...)."""


class Cancelled(LineaError):
    """The user cancelled a running stage."""
