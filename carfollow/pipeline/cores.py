"""One machine's cores shared by the jobs of several local sweeps that run side by side.

The reproduce pipeline starts its calibration sweeps (the batched kinds' jobs, the per-driver
kinds' jobs) together also on one machine, so that IDM's GA jobs take a core as soon as a long
DDPG job of the other sweep leaves one idle, instead of waiting for that whole sweep to end. Each
sweep's joblib launcher starts its own workers; this Hydra callback makes every job take one of
``cores`` slots before it runs and give it back after, so no more than ``cores`` jobs run at once
whatever the number of sweeps. A slot is an exclusive ``flock`` on a file in ``folder``: the
kernel releases it when its process ends, killed or not, so no slot is ever lost. Waiting jobs
queue: the job of the lowest ``priority`` (the sweep's place in the pipeline: the batched kinds'
long jobs first, as list scheduling wants), then the one that came first, takes the next free
slot. A job keeps its slot to its end (nothing is preempted), so at the start, when every
sweep's first jobs ask at once, a later sweep's job must not take a slot before the earlier
sweeps' jobs have asked (seen without this rule: IDM's two GA jobs took both slots and the DDPG
jobs waited behind them): the pipeline writes ``expect-<priority>`` (how many jobs of that sweep
start at once), every job leaves an ``arrived-<priority>-...`` mark when it asks, and a job waits
until every earlier sweep's marks reach their count, or ``startup_wait`` seconds after the
expectation was written (a sweep that failed to start). The callback is not part of a job's
code (``carfollow.train`` does not import it), so it changes no job's fingerprint; the time spent
waiting is not in the job's fit time.
"""

from __future__ import annotations

import fcntl
import logging
import os
import time
from pathlib import Path

from hydra.experimental.callback import Callback

log = logging.getLogger(__name__)


def overrides(folder: Path, cores: int, priority: int) -> list[str]:
    """The ``carfollow.train -m`` overrides that put a sweep's jobs on the shared slots."""
    from .sweep import _value

    key = "+hydra.callbacks.cores"
    return [f"{key}._target_={__name__}.CoreSlots", f"{key}.folder={_value(str(folder))}", f"{key}.cores={int(cores)}",
            f"{key}.priority={int(priority)}"]


def expect(folder: Path, counts: list[int]) -> None:
    """Before the sweeps start: sweep ``i`` (priority ``i``) starts ``counts[i]`` jobs at once.
    Clears the marks of an earlier invocation."""
    folder.mkdir(parents=True, exist_ok=True)
    for old in [*folder.glob("arrived-*"), *folder.glob("expect-*")]:
        old.unlink(missing_ok=True)
    for i, n in enumerate(counts):
        (folder / f"expect-{i:03d}").write_text(str(int(n)))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


class CoreSlots(Callback):
    """Take one of ``cores`` slots (files ``core-<i>`` in ``folder``) before each job, give it back
    after. ``poll`` is the wait, in seconds, between two looks at the queue."""

    def __init__(self, folder: str, cores: int, priority: int = 0, poll: float = 0.5,
                 startup_wait: float = 120.0) -> None:
        if int(cores) < 1:
            raise ValueError(f"cores={cores}: give at least one core")
        self.folder, self.cores, self.priority, self.poll = Path(folder), int(cores), int(priority), float(poll)
        self.startup_wait = float(startup_wait)
        self._fd: int | None = None

    def _earlier_sweeps_arrived(self) -> bool:
        for q in range(self.priority):
            path = self.folder / f"expect-{q:03d}"
            try:
                n, written = int(path.read_text()), path.stat().st_mtime
            except (FileNotFoundError, ValueError):
                continue
            if len(list(self.folder.glob(f"arrived-{q:03d}-*"))) < n and time.time() - written < self.startup_wait:
                return False
        return True

    def _first_in_queue(self, ticket: Path) -> bool:
        waiting = []
        for t in self.folder.glob("queue-*"):
            pid = int(t.name.rsplit("-", 1)[1])
            if t != ticket and not _alive(pid):  # a job killed while it waited
                t.unlink(missing_ok=True)
                continue
            waiting.append(t.name)
        return min(waiting) == ticket.name

    def _take_free_slot(self) -> int | None:
        for i in range(self.cores):
            fd = os.open(self.folder / f"core-{i}", os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                continue
            return fd
        return None

    def acquire(self) -> None:
        """Wait for a slot: queue a ticket, take the first free slot once it heads the queue."""
        self.folder.mkdir(parents=True, exist_ok=True)
        # names sort as (priority, arrival): the queue's order
        ticket = self.folder / f"queue-{self.priority:03d}-{time.time_ns():020d}-{os.getpid()}"
        ticket.touch()
        (self.folder / f"arrived-{self.priority:03d}-{os.getpid()}-{time.time_ns()}").touch()
        start, told = time.monotonic(), False
        try:
            while True:
                if self._earlier_sweeps_arrived() and self._first_in_queue(ticket):
                    self._fd = self._take_free_slot()
                    if self._fd is not None:
                        break
                if not told:
                    log.info("waiting for one of the %d cores the sweeps share (%s)", self.cores, self.folder)
                    told = True
                time.sleep(self.poll)
        finally:
            ticket.unlink(missing_ok=True)
        if told:
            log.info("got a core after %.0f s", time.monotonic() - start)

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def on_job_start(self, config, **kwargs) -> None:
        self.acquire()

    def on_job_end(self, config, job_return, **kwargs) -> None:
        self.release()
