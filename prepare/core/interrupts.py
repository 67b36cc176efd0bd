"""Ctrl-C (SIGINT), at any moment: one line, exit status 130, nothing left running, nothing half done.

A terminal sends SIGINT to the whole process group, so the workers get it too. They ignore it
(``executor``'s worker start); the command alone acts on it. Where the command cannot stop cleanly (while its
modules load, its options are read, workers start or stop, its work folder is released) the signal is held
and acted on once that step is over: ``sigint_held`` for a step, ``holding`` for a whole command outside its
work, which runs ``interruptible``.
"""

from __future__ import annotations

import contextlib
import signal
import threading

INTERRUPTED = "interrupted; rerun to resume"  # outside a stage (inside one, the stage names itself)
NOT_BEGUN = "interrupted before the command began; nothing was done"
STATUS = 130  # as a shell reports SIGINT

_PRESSED: list[int] = []  # Ctrl-C that came while it was held, to be acted on when it can be


def _hold(signum, frame) -> None:
    _PRESSED.append(signum)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def hold_while_loading():
    """Hold Ctrl-C from now until ``loaded``: while the command's modules load. Returns the handler before."""
    if not _main_thread() or signal.getsignal(signal.SIGINT) is None:
        return None
    return signal.signal(signal.SIGINT, _hold)


def loaded(before) -> bool:
    """The modules are loaded: SIGINT goes back to ``before``. Whether Ctrl-C came meanwhile."""
    if before is not None:
        signal.signal(signal.SIGINT, before)
    pressed = bool(_PRESSED)
    _PRESSED.clear()
    return pressed


@contextlib.contextmanager
def holding():
    """Hold Ctrl-C around a command (its options, its cleanup); yields a function that says, at the end,
    whether one came that nothing acted on."""
    before = signal.getsignal(signal.SIGINT)
    ours = before is not None and _main_thread()
    if ours:
        signal.signal(signal.SIGINT, _hold)
    try:
        yield lambda: bool(_PRESSED)
    finally:
        if ours:
            signal.signal(signal.SIGINT, before)
        _PRESSED.clear()


class NotBegun(KeyboardInterrupt):
    """Ctrl-C came before the command's work began."""


@contextlib.contextmanager
def interruptible():
    """Where a command does its work: Ctrl-C raises KeyboardInterrupt there (``NotBegun`` for one held since
    before the work began)."""
    held = signal.getsignal(signal.SIGINT) is _hold and _main_thread()
    if held:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        if _PRESSED:
            _PRESSED.clear()
            signal.signal(signal.SIGINT, _hold)
            raise NotBegun
    try:
        yield
    finally:
        if held:
            signal.signal(signal.SIGINT, _hold)


@contextlib.contextmanager
def sigint_held():
    """Hold Ctrl-C while the block runs, for a step that must not stop half done (starting workers, stopping
    them). A process started within starts with SIGINT blocked, so that a worker never sees it; in this
    process a Ctrl-C that came is acted on as the block ends, by the handler it would have met (in the main
    thread, where Python handles signals, and where that handler is Python's)."""
    before = signal.getsignal(signal.SIGINT)
    ours = callable(before) and _main_thread()
    pressed = []
    if ours:
        signal.signal(signal.SIGINT, lambda signum, frame: pressed.append(signum))
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if hasattr(signal, "pthread_sigmask") else None
    try:
        yield
    finally:
        if blocked is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        if ours:
            signal.signal(signal.SIGINT, before)
            if pressed:
                before(signal.SIGINT, None)


def deaf() -> None:
    """In a worker, first: ignore Ctrl-C, which the parent alone acts on (it was started with SIGINT blocked,
    ``sigint_held``; ignored, the signal is dropped)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
