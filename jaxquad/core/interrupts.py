"""Ctrl-C and SIGTERM that are never lost, never crash, and are told truthfully.

Python's own SIGINT handler raises KeyboardInterrupt wherever the interpreter is. When that is a garbage-collector
callback or a __del__ (JAX registers a callback that runs on most collections), Python prints "Exception ignored"
and the interrupt is gone: a sweep told to stop flies on to its end. `catching_ctrl_c()`, around every command of
the command line, installs a handler that also records the signal (and keeps Python from printing the dropped
interrupt's traceback); every long loop (the chunks of a sweep or a convergence study, the steps of a tuning run or a
search, the rows of the sample-time study) calls `stop_if_interrupted()` between its chunks or steps, so an interrupt
swallowed inside one stops the run at the next. SIGTERM is handled as SIGINT is, and exits 143 (`exit_status`).

A KeyboardInterrupt raised inside JAX's lowering or compile (in a Python callback that C++ code is running) can leave
XLA's state half-built, and the process then dies by SIGSEGV at its exit. `deferred()` holds the interrupt until the
block ends: jaxquad.core.programs compiles under it, so an interrupt during a compile stops the run just after it.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

_requested: int | None = None
"""The signal of an interrupt not yet raised by stop_if_interrupted (or one held by deferred())."""
_last = signal.SIGINT
"""The signal of the latest interrupt (its exit status)."""
_holding: list[str] = []
"""What each open deferred() block is doing, innermost last."""
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """An interrupt that says what was kept: `what` is one sentence, true of the files on disk (e.g. "6 steps saved
    in run.npz; run the same command with --resume to continue", or "nothing was saved yet")."""

    def __init__(self, what: str):
        super().__init__(what)
        self.what = what


def _on_signal(signum, frame) -> None:
    global _requested, _last
    told, _requested, _last = _requested is not None, signum, signum
    if _holding:
        if not told:
            print(f"\njaxquad: stopping once the {_holding[-1]} in progress ends", file=sys.stderr)
        return
    raise KeyboardInterrupt


def _default(sig: int):
    return signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL


@contextmanager
def catching_ctrl_c() -> Iterator[None]:
    """Record every SIGINT and SIGTERM while the block runs, and raise KeyboardInterrupt at once as Python does for
    SIGINT.

    Only for a signal whose handler is Python's default, in the main thread: a SIGINT ignored (a run started under
    nohup) stays ignored, and a handler of someone else's (a notebook's kernel) stays in place.
    """
    global _requested, _last
    ours = [s for s in SIGNALS if signal.getsignal(s) is _default(s)]
    if threading.current_thread() is not threading.main_thread() or signal.SIGINT not in ours:
        yield
        return
    _requested, _last, hook = None, signal.SIGINT, sys.unraisablehook

    def unraisable(u) -> None:  # a dropped Ctrl-C is recorded, and raised at the next chunk or step
        if not isinstance(u.exc_value, KeyboardInterrupt):
            hook(u)

    for s in ours:
        signal.signal(s, _on_signal)
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        for s in ours:
            signal.signal(s, _default(s))
        sys.unraisablehook = hook
        _requested = None


@contextmanager
def deferred(what: str = "compile") -> Iterator[None]:
    """Hold an interrupt that arrives in the block (saying so on stderr, as "stopping once the {what} in progress
    ends") and raise it as KeyboardInterrupt when the outermost such block ends."""
    _holding.append(what)
    try:
        yield
    finally:
        _holding.pop()
    if not _holding:
        stop_if_interrupted()


def stop_if_interrupted() -> None:
    """Raise KeyboardInterrupt if an interrupt came under catching_ctrl_c() since the last call (one a callback
    swallowed, or one deferred() held)."""
    global _requested
    if _requested is not None:
        _requested = None
        raise KeyboardInterrupt


def exit_status() -> int:
    """The exit status of the latest interrupt: 130 for Ctrl-C (SIGINT), 143 for SIGTERM (128 + the signal)."""
    return 128 + int(_last)


def interrupt_name() -> str:
    """The latest interrupt, as the user would name it."""
    return "Ctrl-C" if _last == signal.SIGINT else signal.Signals(_last).name


def leave_at_once(status: int) -> None:
    """End the process now with this status, after flushing stdout and stderr: an interrupted command's last step
    (no interpreter teardown runs while XLA's own threads may still be compiling)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


def _command_line() -> bool:
    """Whether this process is the command line (`jaxquad ...` or `python -m jaxquad ...`)."""
    return os.path.basename(sys.argv[0]) == "jaxquad" or sys.orig_argv[1:3] == ["-m", "jaxquad"]


@contextmanager
def starting() -> Iterator[None]:
    """Around `import jaxquad`: the command line, interrupted while it imports or refused by a bad environment
    variable, says so in one line and ends (130, or 2 as for any bad input); anywhere else the exception goes on as
    Python raises it."""
    from jaxquad.core.errors import JaxquadError

    try:
        yield
    except KeyboardInterrupt:
        if not _command_line():
            raise
        print("\njaxquad: interrupted (Ctrl-C) while starting; nothing was run or saved", file=sys.stderr)
        leave_at_once(130)
    except JaxquadError as e:
        if not _command_line():
            raise
        print(f"jaxquad: error: {e}", file=sys.stderr)
        leave_at_once(2)
