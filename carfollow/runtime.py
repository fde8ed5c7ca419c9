"""Process-wide settings for compute-bound jobs: torch's thread pools and the C allocator.

Every process that fits or evaluates models (a calibration job, the reproduce pipeline, an
adaptivity worker, the benchmarks) calls :func:`prepare_process` first.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import sys
import threading
import time

import torch

log = logging.getLogger(__name__)

# glibc's mallopt() parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_MAX = 32 << 20  # the largest value glibc accepts on 64-bit systems
_TRIM_THRESHOLD = 1 << 30


def set_threads(n: int) -> None:
    """Pin torch's thread pools so parallel sweep jobs on a small machine do not oversubscribe."""
    os.environ.setdefault("OMP_NUM_THREADS", str(n))
    torch.set_num_threads(max(1, n))
    try:
        torch.set_num_interop_threads(max(1, n))
    except RuntimeError:  # already set in this process
        pass


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed blocks for reuse instead of handing them back to the kernel.

    By default glibc serves each block above a moving threshold (128 KiB up to 32 MiB) with a fresh
    ``mmap`` and returns the top of the heap once twice that is free. A batched DDPG update
    allocates and frees a few ``(K, hidden, minibatch)`` activations per step (2 MB for the
    reaction-time variants' K = 20, 100 hidden units, minibatch 256). Depending on the heap's
    history those come back as fresh pages on every step: in a fresh benchmark process about 200
    page faults per agent-step and a third of the CPU time in the kernel zeroing pages
    (experiments/bench_ddpg_rt.py); in the pipeline's jobs the thresholds had usually moved out
    of the way already. Pinning both makes the speed independent of that history. The arithmetic
    is unchanged; the process keeps its peak heap. Returns whether the setting took (False off
    glibc)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX) == 1 and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
    if not ok:
        log.debug("mallopt refused the allocator thresholds; freed memory goes back to the kernel")
    return ok


def prepare_process(threads: int) -> None:
    """``threads`` torch threads, and freed memory kept for reuse (:func:`keep_freed_memory`)."""
    if int(threads) < 1:
        from .errors import ConfigError

        raise ConfigError(f"threads={threads}: a job needs at least 1 torch thread")
    set_threads(threads)
    keep_freed_memory()


def physical_memory() -> int:
    """Bytes of RAM of this machine; 0 when the platform does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def check_fits_memory(what: str, needed: int) -> None:
    """Refuse a setting (``what``, e.g. ``"nna: batch_size=10**9"``) whose tensors would take more than
    half this machine's memory, before the allocator dies without naming it."""
    total = physical_memory()
    if total and needed > total // 2:
        raise ValueError(f"{what} needs about {needed / 2**30:.1f} GiB, more than half this machine's memory "
                         f"({total / 2**30:.0f} GiB); lower it")


_watchdog: threading.Thread | None = None
_idle = threading.Event()
_idle.set()


@contextlib.contextmanager
def ended_with_parent(poll: float = 0.5, grace: float = 30.0):
    """While the block runs a job, end it once this process's parent is gone; the process exits
    then too. For the worker processes of a local multirun (Hydra's joblib launcher): ``kill -9``
    of the sweep would leave them running under PID 1, holding their job's lock and racing a
    resumed run for its checkpoints. A parent's death shows as a change of ``getppid()``; the job
    gets SIGTERM (its cleanup runs, :func:`carfollow.ledger.interrupt_on_signals`), up to
    ``grace`` s, then the worker exits. One watcher per process: workers are reused for several jobs."""
    global _watchdog
    if _watchdog is None:
        parent = os.getppid()

        def watch():
            while os.getppid() == parent:
                time.sleep(poll)
            log.warning("the process that started this worker (pid %d) is gone: stopping", parent)
            if not _idle.is_set():
                os.kill(os.getpid(), signal.SIGTERM)
                _idle.wait(grace)
            os._exit(128 + signal.SIGTERM)

        _watchdog = threading.Thread(target=watch, name="ended-with-parent", daemon=True)
        _watchdog.start()
    _idle.clear()
    try:
        yield
    finally:
        _idle.set()


def resolve_device(device: str, key: str = "device", here: bool = True) -> torch.device:
    """The torch device a ``device=`` setting names (``cpu``, ``cuda``, ``cuda:N``), checked before
    any work: a device this machine does not have is a :class:`~carfollow.errors.ConfigError`
    naming the key, not a CUDA error deep inside the first fit. ``here=False`` checks the spelling
    only (the jobs run elsewhere, e.g. on SLURM nodes, and each checks its own machine)."""
    from .errors import ConfigError

    text = str(device).strip()
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        raise ConfigError(f"{key}={device!r}: not a device; use cpu, cuda or cuda:N") from None
    if dev.type == "cpu":
        if dev.index not in (None, 0):
            raise ConfigError(f"{key}={device!r}: there is one cpu device; use {key}=cpu")
        return torch.device("cpu")
    if dev.type != "cuda":
        raise ConfigError(f"{key}={device!r}: only cpu and cuda (cuda:N) are supported")
    if not here:
        return dev
    if not torch.cuda.is_available():
        raise ConfigError(f"{key}={device} but torch.cuda.is_available() is False (torch {torch.__version__}, "
                          f"CUDA build {torch.version.cuda or 'none'}): run on a machine with a CUDA GPU and a "
                          f"CUDA build of torch, or use {key}=cpu")
    count = torch.cuda.device_count()
    if dev.index is not None and dev.index >= count:
        raise ConfigError(f"{key}={device}: this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})")
    # index 0 for a bare "cuda" (what torch means by it): asking torch.cuda.current_device() would
    # start a CUDA context in a process that only checks, e.g. the reproduce pipeline
    return torch.device("cuda", dev.index if dev.index is not None else 0)
