"""An interrupted sweep takes its worker processes with it."""

import os
import signal
import sys
import threading
import time

import pytest

from carfollow.pipeline.sweep import run_in_group

from .helpers import LAUNCHER, alive


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("worker", ["polite", "stubborn"])
def test_interrupted_sweep_ends_the_launchers_workers(tmp_path, worker):
    pidfile = tmp_path / "worker.pid"

    def ctrl_c_once_the_worker_runs():
        while not (pidfile.exists() and pidfile.read_text()):
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGINT)

    # a shell starts background jobs with SIGINT ignored: make Ctrl-C Python's here, as at a terminal
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=ctrl_c_once_the_worker_runs, daemon=True).start()
        with pytest.raises(KeyboardInterrupt):
            run_in_group([sys.executable, "-c", LAUNCHER, str(pidfile), worker], grace=1.0)
    finally:
        signal.signal(signal.SIGINT, previous)
    worker = int(pidfile.read_text())
    deadline = time.time() + 10
    while alive(worker) and time.time() < deadline:
        time.sleep(0.05)
    assert not alive(worker), "the launcher's worker outlived the interrupted sweep"


def test_failed_sweep_raises():
    with pytest.raises(Exception, match="exit status 3"):
        run_in_group([sys.executable, "-c", "raise SystemExit(3)"])
