"""Bookkeeping that survives interruptions: stage and fit-time ledgers, the training lock."""

import json
import subprocess
import sys
import time

import pytest

from carfollow.ledger import FitClock, Stages, exclusive, read_ledger


def test_stage_ledger_adds_up_invocations_and_records_interruptions(tmp_path):
    ledger = tmp_path / "stages" / "timings.json"

    def interrupted():
        time.sleep(0.05)
        raise KeyboardInterrupt

    first = Stages(ledger)
    first.run("data", time.sleep, 0.02)
    with pytest.raises(KeyboardInterrupt):
        first.run("calibrate", interrupted)
    # killed outright (no handler runs): the heartbeat has recorded the time up to its last beat
    code = (f"import time; from carfollow.ledger import Stages; "
            f"Stages({str(ledger)!r}, every=0.02).run('calibrate', time.sleep, 60)")
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            invs = json.loads(ledger.read_text())["invocations"]
            if len(invs) == 2 and invs[1]["stages"].get("calibrate", 0) >= 0.1:
                break
            time.sleep(0.02)
    finally:
        proc.kill()
        proc.wait()
    last = Stages(ledger)
    last.run("calibrate", time.sleep, 0.02)
    summary = last.summary()
    assert summary["invocations"] == 3 and summary["interrupted"] == ["calibrate", "calibrate"]
    assert summary["stages"]["calibrate"] >= 0.05 + 0.1 + 0.02 and summary["stages"]["data"] >= 0.02
    assert summary["stages"]["total"] == pytest.approx(sum(v for k, v in summary["stages"].items() if k != "total"))
    assert len(json.loads(ledger.read_text())["invocations"]) == 3


def test_fit_clock_counts_every_invocation_of_an_interrupted_job(tmp_path):
    path = tmp_path / "fit_time.json"
    with pytest.raises(KeyboardInterrupt), FitClock(path, every=0.01):
        deadline = time.time() + 30  # the heartbeat alone writes the running count meanwhile
        while not path.exists() and time.time() < deadline:
            time.sleep(0.005)
        assert path.exists(), "no heartbeat"
        raise KeyboardInterrupt
    first = json.loads(path.read_text())
    assert first["invocations"] == 1
    with FitClock(path) as clock:
        time.sleep(0.02)
    assert clock.invocations == 2 and clock.before == first["seconds"]
    assert json.loads(path.read_text())["seconds"] >= first["seconds"] + 0.02


def test_unreadable_ledger_is_kept_aside_not_fatal(tmp_path):
    path = tmp_path / "timings.json"
    path.write_text('{"invocations": [')  # cut short
    assert read_ledger(path, {"invocations": []}) == {"invocations": []}
    assert not path.exists() and (tmp_path / "timings.json.corrupt").exists()
    Stages(path).run("data", time.sleep, 0)
    assert len(json.loads(path.read_text())["invocations"]) == 1


def test_a_state_cannot_be_trained_by_two_processes(tmp_path):
    state = tmp_path / "train_state.pt"
    code = ("import sys, time; from carfollow.ledger import exclusive\n"
            "with exclusive(sys.argv[1]):\n    print('locked', flush=True); time.sleep(60)")
    holder = subprocess.Popen([sys.executable, "-c", code, str(state)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RuntimeError, match=f"another process \\(pid {holder.pid}\\)"), exclusive(state):
            pass
    finally:
        holder.kill()
        holder.wait()
    with exclusive(state):  # free again once the holder is gone
        pass
