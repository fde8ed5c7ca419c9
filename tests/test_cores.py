"""The core slots that local sweeps side by side share (carfollow.pipeline.cores), and the
pipeline's use of them: the sweeps overlap, no more jobs run than cores, and finished jobs are
reused (the callback is not part of any job's fingerprint)."""

import multiprocessing as mp
import subprocess
import sys
import time
from pathlib import Path

import pytest

from carfollow.pipeline import cores, sweep
from carfollow.pipeline.cores import CoreSlots


def _job(folder: str, n: int, priority: int, log: str, name: str, hold: float, startup_wait: float = 120.0) -> None:
    slots = CoreSlots(folder, n, priority=priority, poll=0.02, startup_wait=startup_wait)
    slots.acquire()
    with open(log, "a") as f:
        f.write(f"{time.monotonic():.6f} start {name}\n")
    time.sleep(hold)
    with open(log, "a") as f:
        f.write(f"{time.monotonic():.6f} end {name}\n")
    slots.release()


def _events(log: Path) -> list[tuple[float, str, str]]:
    rows = [line.split() for line in log.read_text().splitlines()]
    return sorted((float(t), what, name) for t, what, name in rows)


def _most_at_once(events) -> int:
    running = most = 0
    for _, what, _ in events:
        running += 1 if what == "start" else -1
        most = max(most, running)
    return most


@pytest.mark.parametrize("n", [1, 2])
def test_no_more_jobs_run_than_cores(tmp_path, n):
    ctx = mp.get_context("spawn")
    log = tmp_path / "log"
    procs = [ctx.Process(target=_job, args=(str(tmp_path / "slots"), n, i % 2, str(log), f"j{i}", 0.3))
             for i in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    events = _events(log)
    assert len(events) == 8 and _most_at_once(events) == n
    assert not list((tmp_path / "slots").glob("queue-*"))  # every ticket taken back


def _wait_for_tickets(folder: Path, k: int) -> None:
    deadline = time.monotonic() + 30
    while len(list(folder.glob("queue-*"))) < k:
        assert time.monotonic() < deadline, "the waiters never queued"
        time.sleep(0.02)


def test_the_first_sweeps_jobs_go_first(tmp_path):
    """A waiting job of a lower priority (an earlier sweep) takes the freed slot before one of a
    later sweep that has waited longer; among equals the first to come goes first."""
    ctx = mp.get_context("spawn")
    folder, log = tmp_path / "slots", tmp_path / "log"
    held = CoreSlots(str(folder), 1)
    held.acquire()
    late = ctx.Process(target=_job, args=(str(folder), 1, 1, str(log), "later-sweep", 0.05))
    late.start()
    _wait_for_tickets(folder, 1)
    first = ctx.Process(target=_job, args=(str(folder), 1, 0, str(log), "first-sweep-a", 0.05))
    first.start()
    _wait_for_tickets(folder, 2)
    second = ctx.Process(target=_job, args=(str(folder), 1, 0, str(log), "first-sweep-b", 0.05))
    second.start()
    _wait_for_tickets(folder, 3)
    held.release()
    for p in (late, first, second):
        p.join(60)
        assert p.exitcode == 0
    order = [name for _, what, name in _events(log) if what == "start"]
    assert order == ["first-sweep-a", "first-sweep-b", "later-sweep"]


def test_a_later_sweep_waits_for_the_first_sweeps_jobs_to_ask(tmp_path):
    """At the start no job holds a slot: a later sweep's job that asks first still leaves the slot
    to the earlier sweep's job, once that has asked (and, cores free, then takes the other)."""
    ctx = mp.get_context("spawn")
    folder, log = tmp_path / "slots", tmp_path / "log"
    cores.expect(folder, [1, 2])
    late = ctx.Process(target=_job, args=(str(folder), 2, 1, str(log), "later-sweep", 0.3))
    late.start()
    _wait_for_tickets(folder, 1)
    time.sleep(1.0)
    assert not log.exists(), "a later sweep's job took a slot before the first sweep's job asked"
    first = ctx.Process(target=_job, args=(str(folder), 2, 0, str(log), "first-sweep", 0.3))
    first.start()
    for p in (late, first):
        p.join(60)
        assert p.exitcode == 0
    events = _events(log)
    assert [name for _, what, name in events if what == "start"] == ["first-sweep", "later-sweep"]
    assert _most_at_once(events) == 2


def test_a_sweep_that_never_asks_holds_nobody_up_for_long(tmp_path):
    folder, log = tmp_path / "slots", tmp_path / "log"
    cores.expect(folder, [1])
    _job(str(folder), 1, 1, str(log), "later-sweep", 0.0, startup_wait=0.3)
    assert [name for _, what, name in _events(log) if what == "start"] == ["later-sweep"]
    cores.expect(folder, [3])  # a new invocation clears the last one's marks
    assert not list(folder.glob("arrived-*")) and (folder / "expect-000").read_text() == "3"


def test_a_killed_waiters_ticket_does_not_block_the_queue(tmp_path):
    folder = tmp_path / "slots"
    folder.mkdir()
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    (folder / f"queue-000-{0:020d}-{gone.pid}").touch()  # heads the queue, its process is gone
    slots = CoreSlots(str(folder), 1, priority=5, poll=0.02)
    slots.acquire()
    slots.release()
    assert not list(folder.glob("queue-*"))
    with pytest.raises(ValueError, match="cores=0"):
        CoreSlots(str(folder), 0)


def test_local_sweeps_run_side_by_side_on_shared_cores(tmp_path, monkeypatch):
    """calibrate_stage with the local launcher: every sweep in one run_in_groups call, each with
    the slots callback (priority = the sweep's place, cores = the launcher's n_jobs); with basic,
    one call per sweep and no callback."""
    from hydra import compose, initialize_config_dir

    from carfollow import reproduce
    from carfollow.data import Dataset
    from carfollow.train import CONF_DIR

    from .helpers import periods_of

    calls = []
    monkeypatch.setattr(sweep, "run_in_groups", lambda cmds, env=None, grace=10.0: calls.append(cmds))
    monkeypatch.setattr(sweep, "collect", lambda jobs, runs, name: {})
    ds = Dataset(periods_of(["a", "b"]))
    for launcher, args, n_calls, n in (("local", [], 1, 2), ("local", ["hydra.launcher.n_jobs=3"], 1, 3),
                                       ("basic", [], 3, None)):
        calls.clear()
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose(config_name="reproduce", overrides=["experiment=tiny", "models=[ddpg_v,idm,loess]",
                                                           f"launcher={launcher}", f"launcher_args={args}",
                                                           f"paths.root={tmp_path}"])
        reproduce.calibrate_stage(cfg, ds, tmp_path / "runs")
        assert len(calls) == n_calls and sum(len(c) for c in calls) == 3
        cmds = [c for batch in calls for c in batch]
        if n is None:
            assert not any("cores" in a for c in cmds for a in c)
            continue
        for i, cmd in enumerate(cmds):
            assert cmd[-4:] == cores.overrides(tmp_path / "runs" / ".cores", n, priority=i)
        # jobs each sweep starts at once: DDPG's one batched job, IDM's 2 drivers x 2 seeds, Loess's 2
        assert [(tmp_path / "runs" / ".cores" / f"expect-{i:03d}").read_text() for i in range(3)] == \
            ["1", str(min(n, 4)), str(min(n, 2))]
        assert "model=ddpg_v" in cmds[0]  # the batched kinds' sweep first


@pytest.mark.slow
def test_side_by_side_sweeps_reuse_their_jobs(tmp_path):
    """A real local run of three sweeps on shared slots gives the numbers of one sweep after the
    other (basic launcher), and a second run reuses every job."""
    from hydra import compose, initialize_config_dir

    from carfollow import reproduce
    from carfollow.pipeline.source import dataset_from_config
    from carfollow.train import CONF_DIR

    fitted = {}
    for launcher in ("local", "basic"):
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose(config_name="reproduce", overrides=["experiment=tiny", "models=[nna,idm,loess]", "seeds=[0]",
                                                           f"launcher={launcher}", "progress=false",
                                                           f"paths.root={tmp_path / launcher}"])
        ds = dataset_from_config(cfg.data)
        fitted[launcher] = reproduce.calibrate_stage(cfg, ds, tmp_path / launcher / "runs")
    for model in ("nna", "idm", "loess"):
        assert fitted["local"][model]["per_seed"][0]["drivers"] == fitted["basic"][model]["per_seed"][0]["drivers"], model
    logs = list((tmp_path / "local" / "runs").rglob("train.log"))
    assert len(logs) == 1 + 4 + 4
    assert (tmp_path / "local" / "runs" / ".cores" / "core-1").exists()
    stamp = {p: p.stat().st_mtime_ns for p in (tmp_path / "local" / "runs").rglob("metrics.json")}
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="reproduce", overrides=["experiment=tiny", "models=[nna,idm,loess]", "seeds=[0]",
                                                       "launcher=local", "progress=false",
                                                       f"paths.root={tmp_path / 'local'}"])
    reproduce.calibrate_stage(cfg, dataset_from_config(cfg.data), tmp_path / "local" / "runs")
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
