"""An interrupted sweep takes its worker processes with it."""

import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from carfollow.pipeline.sweep import run_in_group

# a stand-in for the launcher: it starts a worker that would run for two minutes (and, with
# "stubborn", ignores SIGTERM), then waits; the worker writes its pid once it is set up
WORKER = ("import os, signal, sys, time\n"
          "if sys.argv[2] == 'stubborn': signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
          "open(sys.argv[1], 'w').write(str(os.getpid())); time.sleep(120)")
LAUNCHER = ("import subprocess, sys, time; "
            f"subprocess.Popen([sys.executable, '-c', {WORKER!r}, sys.argv[1], sys.argv[2]]); time.sleep(120)")


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("worker", ["polite", "stubborn"])
def test_interrupted_sweep_ends_the_launchers_workers(tmp_path, worker):
    pidfile = tmp_path / "worker.pid"

    def ctrl_c_once_the_worker_runs():
        while not (pidfile.exists() and pidfile.read_text()):
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=ctrl_c_once_the_worker_runs, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        run_in_group([sys.executable, "-c", LAUNCHER, str(pidfile), worker], grace=1.0)
    worker = int(pidfile.read_text())
    deadline = time.time() + 10
    while alive(worker) and time.time() < deadline:
        time.sleep(0.05)
    assert not alive(worker), "the launcher's worker outlived the interrupted sweep"


def test_failed_sweep_raises():
    with pytest.raises(Exception, match="exit status 3"):
        run_in_group([sys.executable, "-c", "raise SystemExit(3)"])
