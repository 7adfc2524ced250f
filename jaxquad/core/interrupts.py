"""Ctrl-C that is never lost.

Python's own SIGINT handler raises KeyboardInterrupt wherever the interpreter is. When that is a garbage-collector
callback or a __del__ (JAX registers a callback that runs on most collections), Python prints "Exception ignored"
and the interrupt is gone: a sweep told to stop flies on to its end. `catching_ctrl_c()`, around every command of
the command line, installs a handler that also records the signal (and keeps Python from printing the dropped
interrupt's traceback); every long loop (the chunks of a sweep or a convergence study, the steps of a tuning run or a
search, the rows of the sample-time study) calls `stop_if_interrupted()` between its chunks or steps, so an interrupt
swallowed inside one stops the run at the next.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

_requested = False


def _on_sigint(signum, frame) -> None:
    global _requested
    _requested = True
    raise KeyboardInterrupt


@contextmanager
def catching_ctrl_c() -> Iterator[None]:
    """Record every SIGINT while the block runs, and raise KeyboardInterrupt at once as Python does.

    Only where Ctrl-C has Python's default handler, in the main thread: a SIGINT ignored (a run started under nohup)
    stays ignored, and a handler of someone else's (a notebook's kernel) stays in place.
    """
    global _requested
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    _requested, hook = False, sys.unraisablehook

    def unraisable(u) -> None:  # a dropped Ctrl-C is recorded, and raised at the next chunk or step
        if not isinstance(u.exc_value, KeyboardInterrupt):
            hook(u)

    signal.signal(signal.SIGINT, _on_sigint)
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.unraisablehook = hook
        _requested = False


def stop_if_interrupted() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C came under catching_ctrl_c() since the last call (one a callback
    swallowed)."""
    global _requested
    if _requested:
        _requested = False
        raise KeyboardInterrupt
