"""The library's one failure type.

Every error that cagejax raises on bad input (a malformed cage or mesh file, an option with a
wrong type or value, a binding that does not fit, a solver that did not converge when asked to
raise) derives from `CagejaxError`, a `ValueError`, so that callers and the command line catch
one type.
"""

from __future__ import annotations


class CagejaxError(ValueError):
    """Base of every error cagejax raises on bad input or a failed solve."""


class OptionError(CagejaxError):
    """An option of a coordinate type (or of a command) with a wrong name, type or value."""


class SolverError(CagejaxError):
    """A solver that did not reach its tolerance, raised only where the caller asked for it."""


class OutsideCageError(CagejaxError):
    """Points given to a coordinate type that is defined only inside the cage (or its convex hull)
    lie outside it; the message names how many and which."""
