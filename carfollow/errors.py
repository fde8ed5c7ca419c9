"""Errors a user can fix (bad data, a bad setting, a job that refuses its folder), and how the
command-line entry points show them: one line naming the file and the problem, no traceback
unless ``HYDRA_FULL_ERROR=1`` asks for one. Everything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys


class UserError(Exception):
    """Something the user can fix; the message says what and where."""


class ConfigError(UserError, ValueError):
    """A setting that cannot be honoured (a kind that does not match its schema, ``threads=0``, ...)."""


class JobRefused(UserError, RuntimeError):
    """A job or report folder that holds results of other inputs, or results edited by hand."""


class Stopped(KeyboardInterrupt):
    """SIGTERM / SIGHUP, raised where the process was (:func:`carfollow.ledger.interrupt_on_signals`)
    so that its cleanup runs as for Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(f"stopped by {signal.Signals(signum).name}; resume with the same command")
        self.signum = signum


def full_errors() -> bool:
    return os.environ.get("HYDRA_FULL_ERROR", "") == "1"


@contextlib.contextmanager
def reported(multirun: bool = False):
    """Wrap an entry point's task function. A :class:`UserError` ends a single run with its message
    as one line on stderr (exit status 1); in a multirun it reaches Hydra as its compact exception,
    which Hydra prints after the line naming the failed job's overrides. A :class:`Stopped` ends
    the process with one line and the signal's exit status (128 + signal number). With
    ``HYDRA_FULL_ERROR=1`` both propagate with their tracebacks."""
    from hydra.errors import CompactHydraException

    try:
        yield
    except UserError as e:
        if full_errors():
            raise
        if multirun:
            raise CompactHydraException(f"error: {e}") from None
        print(f"error: {e}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None
    except Stopped as e:
        if full_errors():
            raise
        print(str(e), file=sys.stderr, flush=True)
        raise SystemExit(128 + e.signum) from None
