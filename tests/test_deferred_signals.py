"""evaluate.workers.DeferredSignals: Ctrl-C and SIGTERM wait for the render's next safe point, where
they are raised through their own handlers, and every handler is back as it was afterwards."""

from __future__ import annotations

import os
import signal
import time

import pytest

from pointsss.evaluate.workers import DeferredSignals


class Stopped(Exception):
    pass


def _raise_stopped(signum, frame):
    raise Stopped(signum)


def _deliver(signum: int) -> None:
    os.kill(os.getpid(), signum)
    time.sleep(0.05)  # the handler runs in the main thread at its next bytecode


def test_sigint_is_held_until_check_then_raised_as_keyboard_interrupt():
    before = signal.getsignal(signal.SIGINT)
    with DeferredSignals() as signals:
        _deliver(signal.SIGINT)  # noted, not raised here
        assert signals.pending and signals.pending[0][0] == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            signals.check()
    assert signal.getsignal(signal.SIGINT) is before


def test_sigterm_goes_through_the_commands_own_handler():
    previous = signal.signal(signal.SIGTERM, _raise_stopped)
    try:
        with DeferredSignals() as signals:
            signals.check()  # nothing came: nothing raised
            _deliver(signal.SIGTERM)
            with pytest.raises(Stopped):
                signals.check()
        assert signal.getsignal(signal.SIGTERM) is _raise_stopped
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_handlers_that_are_not_python_functions_are_left_alone():
    previous = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        with DeferredSignals() as signals:
            assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
            assert signal.SIGTERM not in signals.previous
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, previous)
