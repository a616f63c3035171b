"""Shared test fixtures."""

from __future__ import annotations

import signal

import pytest

_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGALRM)


@pytest.fixture(autouse=True)
def _restore_signal_handlers():
    """Every test leaves the process's signal handlers and interval timer as it found them.

    The command-line entry points tests call in-process (`acmpc.cli.main`, the bench and soak
    mains) install a SIGTERM handler that raises `acmpc.exceptions.Terminated` (a KeyboardInterrupt),
    and a campaign trial arms SIGALRM; left in place, a later signal to the test process would end
    the whole pytest session (or its xdist worker) instead of one test."""
    saved = {sig: signal.getsignal(sig) for sig in _SIGNALS}
    yield
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    for sig, handler in saved.items():
        if signal.getsignal(sig) is not handler and handler is not None:
            signal.signal(sig, handler)
