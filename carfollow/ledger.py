"""Bookkeeping that survives interruptions: wall time over every invocation of a resumed run,
and a lock that keeps two processes from training the same saved state.

A full `make reproduce` outlasts a working session and is resumed in pieces; what it cost is the
sum of its pieces. `Stages` (the pipeline's stages) and `FitClock` (one calibration job) keep a
running total in a small JSON file, rewritten by a heartbeat thread, so even ``kill -9`` loses at
most one heartbeat. `interrupt_on_signals` turns SIGTERM / SIGHUP into KeyboardInterrupt, so that
the cleanup paths (saving the ledger, ending a sweep's workers) run for them too.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path

from .errors import JobRefused, Stopped

log = logging.getLogger(__name__)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through ``<path>.tmp`` and a rename: readers never see half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_ledger(path: Path, empty):
    """The JSON in ``path``, or ``empty`` when there is none. A file that does not parse (a crash
    mid-write on a filesystem without atomic renames, an edit by hand) is kept aside as
    ``<path>.corrupt`` with a warning, so that a resume is not blocked by bookkeeping."""
    path = Path(path)
    if not path.exists():
        return empty
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        aside = path.with_name(path.name + ".corrupt")
        log.warning("%s does not parse (%s); kept as %s, counting from zero", path, e, aside.name)
        os.replace(path, aside)
        return empty


class _Heartbeat:
    """Calls ``fn`` every ``every`` seconds on a daemon thread until stopped (stop joins it)."""

    def __init__(self, fn, every: float, name: str):
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, args=(fn, float(every)), daemon=True, name=name)
        self._thread.start()

    def _loop(self, fn, every: float) -> None:
        while not self._stop.wait(every):
            fn()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


class Stages:
    """Runs the pipeline's named stages and times them. Each invocation's seconds per stage go to
    the ledger file when a stage starts, every ``every`` seconds while it runs, and when it ends or
    fails; ``summary`` adds up every invocation of the output folder."""

    def __init__(self, ledger: Path, every: float = 30.0):
        self.seconds: dict[str, float] = {}
        self.ledger, self.every = Path(ledger), float(every)
        self.history = read_ledger(self.ledger, {"invocations": []})["invocations"]
        # "running": the stage under way; left set in the ledger when the invocation is cut short
        self.entry = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "stages": self.seconds, "running": None}
        self._lock = threading.Lock()

    def run(self, name: str, fn, *args, **kwargs):
        log.info("stage %s: start", name)
        with self._lock:
            self.entry["running"], self._t0 = name, time.perf_counter()
            self._before = self.seconds.get(name, 0.0)
            self.seconds[name] = self._before
        self.save()
        beat = _Heartbeat(self._tick_and_save, self.every, "stage-clock")
        try:
            out = fn(*args, **kwargs)
        finally:
            beat.stop()
            self._tick_and_save()
        with self._lock:
            self.entry["running"] = None
        self.save()
        log.info("stage %s: done in %.1f s", name, self.seconds[name])
        return out

    def _tick_and_save(self) -> None:
        with self._lock:
            name = self.entry["running"]
            if name is not None:
                self.seconds[name] = self._before + time.perf_counter() - self._t0
        self.save()

    def save(self) -> None:
        with self._lock:
            text = json.dumps({"invocations": self.history + [self.entry]}, indent=1)
            self.ledger.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(self.ledger, text)

    def summary(self) -> dict:
        """Seconds per stage summed over every invocation (this one included), the total (each
        invocation's own total where it got that far, else the sum of its stages), and the
        stages earlier invocations were cut short in."""
        stages: dict[str, float] = {}
        total = 0.0
        for inv in self.history + [self.entry]:
            own = {k: v for k, v in inv["stages"].items() if k != "total"}
            for k, v in own.items():
                stages[k] = stages.get(k, 0.0) + v
            total += inv["stages"].get("total", sum(own.values()))
        stages["total"] = total
        return {"invocations": len(self.history) + 1, "stages": stages,
                "interrupted": [inv["running"] for inv in self.history if inv.get("running")]}


class FitClock:
    """Seconds a calibration job has spent fitting over all its invocations (an interrupted job
    resumes from its checkpoints, and what it cost before counts too)."""

    def __init__(self, path: Path, every: float = 30.0):
        self.path, self.every = Path(path), float(every)
        prior = read_ledger(self.path, {})
        self.before = float(prior.get("seconds", 0.0))
        self.invocations = int(prior.get("invocations", 0)) + 1

    @property
    def this(self) -> float:
        """Seconds of this invocation."""
        return time.perf_counter() - self._t0

    def save(self) -> None:
        write_atomic(self.path, json.dumps({"seconds": self.before + self.this, "invocations": self.invocations}))

    def __enter__(self) -> FitClock:
        self._t0 = time.perf_counter()
        self._beat = _Heartbeat(self.save, self.every, "fit-clock")
        return self

    def __exit__(self, *exc) -> None:
        self._beat.stop()
        self.save()


@contextlib.contextmanager
def interrupt_on_signals():
    """SIGTERM / SIGHUP (a closed terminal, a cluster's time limit, `kill`) raise
    :class:`carfollow.errors.Stopped` (a KeyboardInterrupt) in the main thread while the block
    runs, so that its cleanup runs as for Ctrl-C."""
    def handler(signum, frame):
        raise Stopped(signum)

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


@contextlib.contextmanager
def exclusive(state_path: Path):
    """Hold ``<state_path>.lock`` while the block trains that state. A second process that would
    train the same state (an orphan of a run killed with ``kill -9`` still working, or the same
    job started twice) gets a clear error instead of both overwriting each other's checkpoints."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    lock_path = Path(state_path).with_name(Path(state_path).name + ".lock")
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            raise JobRefused(f"{state_path} is being trained by another process (pid {holder}), perhaps "
                               f"left running by an interrupted run; end it (kill {holder}) and start "
                               "again") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock
