"""The base of PromptDrive's expected failures: bad input that a command reports in one line with exit status 2.
Anything else is a bug and keeps its traceback."""

from __future__ import annotations

import errno
import signal
import sys
import threading


class PromptDriveError(Exception):
    """An expected failure; the message names the flag, file or field and what was expected."""


class BadValue(PromptDriveError, ValueError):
    """A flag's or setting's value that is refused (a ValueError too: what these sites raised before)."""


class MissingDependency(PromptDriveError, ImportError):
    """An optional dependency that is not installed; the message says which extra brings it."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is (what was kept is said), but exiting 143."""


def disk_full(e: BaseException) -> bool:
    """Whether `e` is the disk (or a quota) filling up: no driving, data or model fault, and a rerun resumes."""
    return isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT)


def full_disk_status(prog: str, e: OSError) -> int:
    """A command's answer to an OSError: where the disk is full, one line and exit status 2; anything else is
    raised again (a bug or a fault of its own keeps its traceback)."""
    if not disk_full(e):
        raise e
    where = f" writing {e.filename}" if e.filename else ""
    print(f"{prog}: error: the disk is full ({e.strerror}{where}); what was finished is kept and nothing is left "
          "half written: free some space and rerun the same command", file=sys.stderr)
    return 2


def stop_on_sigterm() -> None:
    """Make SIGTERM raise Terminated in the main thread, so a command cleans up and says what it kept."""
    def _raise(signum, frame):
        raise Terminated()

    signal.signal(signal.SIGTERM, _raise)


def interrupted_status(e: KeyboardInterrupt) -> int:
    """The exit status of an interrupted command: 143 for SIGTERM, 130 for Ctrl-C."""
    return 143 if isinstance(e, Terminated) else 130


class TimeLimitExceeded(Exception):
    """A block ran past its time_limit."""


class time_limit:
    """Raise TimeLimitExceeded in the block if it runs longer than `seconds` (a SIGALRM timer, so in the main thread
    only; elsewhere the block runs unbounded). Used for a template's render and an agent's call."""

    def __init__(self, seconds: float | None, what: str = "the call"):
        self.seconds, self.what = seconds, what
        self.armed = bool(seconds) and threading.current_thread() is threading.main_thread() and hasattr(
            signal, "setitimer")

    def _expired(self, signum, frame):
        raise TimeLimitExceeded(f"{self.what} took longer than {self.seconds} s")

    def __enter__(self):
        if self.armed:
            self.previous = signal.signal(signal.SIGALRM, self._expired)
            signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(self, *exc):
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, self.previous)
        return False


def worker_pool(workers: int, initializer=None):
    """A spawn pool whose workers ignore Ctrl-C from their first instruction: Ctrl-C reaches the whole process group,
    and it is the parent's to handle (it stops the pool and says what it kept). An ignored SIGINT survives exec and
    Python leaves it ignored, so a worker still importing cannot print a KeyboardInterrupt traceback."""
    import multiprocessing as mp

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return mp.get_context("spawn").Pool(workers, initializer=initializer)
    finally:
        signal.signal(signal.SIGINT, previous)
