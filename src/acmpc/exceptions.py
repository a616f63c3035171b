"""The exception tree of acmpc: shallow, each carrying what went wrong."""

from __future__ import annotations


class AcmpcError(Exception):
    """Base class of every error raised by acmpc."""


class ConfigError(AcmpcError, ValueError):
    """A configuration field is unknown or has an invalid value.

    ``field`` is the dotted key (``mpc.horizon``); the message names the
    value received and what is allowed.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")

    def __reduce__(self):
        # picklable with its two arguments: a worker process's error reaches the parent (a ProcessPoolExecutor
        # could not unpickle it, and its pool broke for every run after)
        return (type(self), (self.field, self.message))


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C (a KeyboardInterrupt): the run stops and writes what it has."""


def stop_on_sigterm() -> None:
    """From now on SIGTERM (``timeout``, a scheduler, ``kill``) raises `Terminated` in the main thread,
    so a command-line run stops as on Ctrl-C and writes what it has."""
    import signal

    def _raise(signum, frame) -> None:  # noqa: ARG001
        raise Terminated()

    signal.signal(signal.SIGTERM, _raise)


def interrupt_status(exc: BaseException) -> int:
    """Exit status of an interrupted run: 128 + the signal, 143 for SIGTERM, 130 for Ctrl-C."""
    return 143 if isinstance(exc, Terminated) else 130


class SolverUnavailableError(AcmpcError):
    """The requested QP backend is not installed; the message lists what is."""
