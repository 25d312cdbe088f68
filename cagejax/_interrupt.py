"""Ctrl-C that is never lost. Python raises `KeyboardInterrupt` wherever the main thread happens
to be when SIGINT arrives; if that is inside a bare `except:` of a library (an optional import
guard) or a `__del__` (where exceptions are printed and ignored), the interrupt vanishes and the
command would go on to overwrite its output. The command line's handler therefore also latches
the interrupt here, and long loops and every atomic save call `checkpoint()`."""

from __future__ import annotations

import contextlib
import signal
import threading

_latched = threading.Event()


def _handler(signum, frame):
    _latched.set()
    raise KeyboardInterrupt


@contextlib.contextmanager
def latching_sigint():
    """While active (main thread only; elsewhere a no-op), SIGINT is latched and raised."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _latched.clear()


def checkpoint() -> None:
    """Raise `KeyboardInterrupt` if an interrupt was latched (even if something swallowed it)."""
    if _latched.is_set():
        raise KeyboardInterrupt
