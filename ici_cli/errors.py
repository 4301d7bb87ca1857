"""Exceptions that carry the one-line message and the exit code the user sees.

The core raises these instead of printing; ``ici_cli.cli`` turns them into ``ici: error: ...`` on stderr
and the exit code below. Tracebacks are shown only with ``--debug``.
"""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """Exit codes of every ``ici`` command (documented in the README)."""

    OK = 0
    PROCESSING_FAILED = 1  # valid input, but the computation could not produce a result
    USAGE_OR_INPUT = 2  # bad option, unreadable or inconsistent input file (click uses 2 for usage too)
    NO_INPUT_MATCHED = 3  # a glob or folder named no file at all
    PARTIAL_FAILURE = 4  # a batch ran, some items failed, the others were written


class IciError(Exception):
    """Base class: ``str(error)`` is the one line shown to the user."""

    exit_code: ExitCode = ExitCode.PROCESSING_FAILED


class InputError(IciError):
    """An input file or option is missing, unreadable, malformed or inconsistent."""

    exit_code = ExitCode.USAGE_OR_INPUT

    def __init__(self, message: str, *, path: object | None = None) -> None:
        self.path = path
        super().__init__(f"{path}: {message}" if path is not None else message)


class NoInputMatched(InputError):
    """A glob or folder matched no file."""

    exit_code = ExitCode.NO_INPUT_MATCHED


class ProcessingError(IciError):
    """The input was fine but the computation failed (no board found, degenerate geometry, ...)."""

    exit_code = ExitCode.PROCESSING_FAILED


class OutputExists(InputError):
    """The output exists and ``--overwrite`` was not given."""


class PartialFailure(IciError):
    """Some items of a batch failed; the others were written."""

    exit_code = ExitCode.PARTIAL_FAILURE


#: the stopping signals (SIGTERM, SIGHUP) received so far. The command line's handler raises
#: :class:`Terminated`; a library's bare ``except:`` (an optional import, say) may swallow that exception, so
#: every output checks this list again before it is renamed into place.
STOP_SIGNALS: list[int] = []


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived: unwinds like Ctrl-C, so every staged output is removed."""

    def __init__(self, signum: int):
        import signal

        super().__init__(signum)
        self.signum = signum
        self.name = signal.Signals(signum).name


def stop_if_asked() -> None:
    """Raise :class:`Terminated` if a stopping signal arrived, even one whose exception was swallowed."""
    if STOP_SIGNALS:
        raise Terminated(STOP_SIGNALS[0])
