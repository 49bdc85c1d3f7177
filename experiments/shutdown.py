"""Leaving the process after Ctrl-C without a crash in JAX's teardown.

Design notes: docs/design_notes/experiments.md#experimentsshutdownpy
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import NoReturn

INTERRUPTED = 130
"""The exit status of a run stopped by Ctrl-C (128 + SIGINT), as the shells report it."""


def exit_after_interrupt(status: int = INTERRUPTED) -> NoReturn:
    """End the process now with ``status``, skipping the interpreter's teardown.

    Call it after the interrupt's message is printed. It ignores a second Ctrl-C from here on,
    flushes stdout, stderr and the logging handlers, stops any child process
    (``multiprocessing``) still running, and leaves through ``os._exit(status)``.
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not re-enter teardown
    try:
        logging.shutdown()
        _stop_children()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (AttributeError, OSError, ValueError):  # closed, or replaced by None
                pass
        os._exit(status)


def leave(status: int) -> NoReturn:
    """The process exit of a CLI whose ``main`` returned ``status``: ``sys.exit(status)``, except
    after an interrupt (``status == 130``), which leaves through :func:`exit_after_interrupt`.

    For ``if __name__ == "__main__": leave(main(...))``; in-process callers of ``main`` (the
    tests) still get 130 returned.
    """
    if status == INTERRUPTED:
        exit_after_interrupt(status)
    sys.exit(status)


def handle_interrupts() -> None:
    """Make sure that no Ctrl-C is dropped: an interrupt that CPython reports as unraisable (raised
    inside a gc or weakref callback or a ``__del__``) is sent again 50 ms later, so that it
    reaches the run's code. Other unraisable exceptions go to the previous ``sys.unraisablehook``.
    """
    previous = sys.unraisablehook
    if getattr(previous, "_redelivers_interrupts", False):
        return

    def hook(unraisable) -> None:
        if unraisable.exc_type is not None and issubclass(unraisable.exc_type, KeyboardInterrupt):
            timer = threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGINT))
            timer.daemon = True
            timer.start()
            return
        previous(unraisable)

    hook._redelivers_interrupts = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def run_cli(main: Callable[[], int]) -> NoReturn:
    """A CLI's whole process: :func:`handle_interrupts`, then ``main()``, then :func:`leave` with
    its status. For ``if __name__ == "__main__": run_cli(lambda: main(SPEC))``."""
    handle_interrupts()
    leave(main())


def _stop_children(timeout_s: float = 5.0) -> None:
    """Terminate and reap the ``multiprocessing`` children still alive (a study's batch-phase
    worker), which the skipped atexit handler would otherwise have joined."""
    if "multiprocessing" not in sys.modules:
        return
    import multiprocessing

    children = multiprocessing.active_children()
    for child in children:
        child.terminate()
    for child in children:
        child.join(timeout_s)
