"""Progress lines of long stages: at most one per interval, with rate and ETA, progress=false too."""

import logging
from dataclasses import replace

import pytest

from carfollow import progress
from carfollow.progress import RateLog, duration

LOG = logging.getLogger("test.progress")


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def lines(caplog):
    return [r.getMessage() for r in caplog.records]


def test_a_line_at_most_every_interval_with_rate_and_eta(caplog):
    caplog.set_level(logging.INFO, logger="test.progress")
    clock = Clock()
    tick = RateLog(LOG, "ddpg_v x20 episode 3/60", 1000, "steps", every=30, clock=clock)
    notes = []

    def note():
        notes.append(clock.t)
        return "4200 agent-steps"

    for t, done, written in ((10, 50, False), (29.9, 290, False), (30, 300, True), (45, 450, False),
                             (59.9, 600, False), (60, 600, True), (200, 1000, True)):
        clock.t = 100 + t
        assert tick(done, note) is written
    assert lines(caplog) == [
        "ddpg_v x20 episode 3/60: 300/1000 steps (30 %), 10 steps/s, 30 s elapsed, ETA 1 min 10 s, 4200 agent-steps",
        "ddpg_v x20 episode 3/60: 600/1000 steps (60 %), 10 steps/s, 1 min 00 s elapsed, ETA 40 s, 4200 agent-steps",
        "ddpg_v x20 episode 3/60: 1000/1000 steps (100 %), 5 steps/s, 3 min 20 s elapsed, ETA 0 s, 4200 agent-steps"]
    assert notes == [130, 160, 300]  # the note is computed for the lines written only
    assert tick.lines == 3


def test_an_upper_bound_a_shrinking_total_and_no_progress_yet(caplog):
    caplog.set_level(logging.INFO, logger="test.progress")
    clock = Clock()
    tick = RateLog(LOG, "idm 3: GA of 12 run(s)", 3600, "run-generations", every=30, upper_bound=True, clock=clock)
    clock.t += 40
    tick(0)
    tick.total -= 1600  # runs that stalled early
    clock.t += 40
    tick(400, "best fitness 0.1234")
    assert lines(caplog) == [
        "idm 3: GA of 12 run(s): 0/3600 run-generations (0 %), 0 run-generations/s, 40 s elapsed, ETA at most ?",
        "idm 3: GA of 12 run(s): 400/2000 run-generations (20 %), 5 run-generations/s, 1 min 20 s elapsed, "
        "ETA at most 5 min 20 s, best fitness 0.1234"]


def test_durations_read_naturally():
    assert [duration(s) for s in (0, 44.6, 60, 185, 3599, 3600, 7620, float("inf"))] == [
        "0 s", "45 s", "1 min 00 s", "3 min 05 s", "59 min 59 s", "1 h 00 min", "2 h 07 min", "?"]


# --- every long stage logs within itself with progress=false ---------------------------------------
@pytest.fixture
def every_call(monkeypatch, caplog):
    """Every call writes a line (the interval set to 0), captured at INFO."""
    monkeypatch.setattr(progress, "EVERY_S", 0.0)
    caplog.set_level(logging.INFO, logger="carfollow")
    return caplog


def test_a_ddpg_episode_logs_its_steps(every_call, tmp_path):
    from carfollow.data.dataset import Dataset

    from .helpers import ddpg_trainer, make_periods

    data = Dataset(make_periods("a", 3, 1, 40, 1) + make_periods("b", 3, 1, 30, 2))
    ddpg_trainer(data, ["a", "b"], tmp_path, episodes=1).run(resume=False)
    steps = [m for m in lines(every_call) if m.startswith("ddpg_v x2 episode 1/1: ")]
    # the longest episode: a's 2 training periods (the third is the selection slice) of 40 samples, 39 steps each
    # one line before each step: the steps done so far
    assert steps[0].startswith("ddpg_v x2 episode 1/1: 0/78 steps (0 %), ") and "elapsed, ETA at most" in steps[0]
    assert steps[-1].startswith("ddpg_v x2 episode 1/1: 77/78 steps (99 %)")
    assert steps[-1].endswith(f"{77 + 2 * 29} agent-steps")  # b: 2 periods of 30 samples, finished
    assert len(steps) == 78


def test_nna_and_rnn_log_their_updates(every_call):
    from carfollow.models.nna import NNaConfig, train_nets
    from carfollow.models.rnn import RNNConfig, train_rnns

    from .helpers import law_periods, linear_law_periods

    train_nets([law_periods(2, 0, n=60)], [0], NNaConfig(epochs=2, batch_size=32), desc="nna")
    train_rnns([linear_law_periods(2, 0, n=40)], [0], RNNConfig(hidden=4, epochs=2, batch_periods=1), desc="rnn")
    msgs = lines(every_call)
    assert "nna: 1 network(s): 1/8 updates (12 %)" in msgs[0] and "ETA at most" in msgs[0]
    assert any(m.startswith("nna: 1 network(s): 8/8 updates") and m.endswith("1 epoch(s) done, 0/1 stopped early or finished")
               for m in msgs)
    assert any(m.startswith("rnn: 1 RNN(s): 4/4 updates (100 %)") for m in msgs)


def test_the_idm_ga_logs_its_generations(every_call):
    from carfollow.models.calibrate_ga import calibrate
    from carfollow.models.idm import IDMConfig

    from .helpers import known_idm_periods

    cfg = IDMConfig(population=10, max_generations=3, stall_generations=3, runs=2, lockstep=1)
    calibrate(known_idm_periods(n_periods=1), cfg, seed=0, desc="idm a")
    msgs = [m for m in lines(every_call) if m.startswith("idm a: GA of 2 run(s): ")]
    assert msgs[0].startswith("idm a: GA of 2 run(s): 1/6 run-generations") and "best fitness" not in msgs[0]
    assert msgs[-1].startswith("idm a: GA of 2 run(s): 6/6 run-generations (100 %)") and "best fitness" in msgs[-1]
    assert len(msgs) == 6


def test_the_idm_ga_in_worker_processes_logs_while_it_waits_and_gives_the_same_runs(every_call):
    """With ``workers`` the runs' groups end in other processes: the parent wakes at least every
    interval to log, and the runs are those of one process."""
    from carfollow.models.calibrate_ga import calibrate
    from carfollow.models.idm import IDMConfig

    from .helpers import known_idm_periods

    periods = known_idm_periods(n_periods=1)
    cfg = IDMConfig(population=10, max_generations=3, stall_generations=3, runs=2, lockstep=1)
    _, alone = calibrate(periods, cfg, seed=0)
    _, parallel = calibrate(periods, replace(cfg, workers=2), seed=0, desc="idm b")
    assert [r.as_dict() for r in parallel] == [r.as_dict() for r in alone]
    msgs = [m for m in lines(every_call) if m.startswith("idm b: GA: ")]
    assert msgs and msgs[-1].startswith("idm b: GA: 2/2 runs (100 %)") and "best fitness" in msgs[-1]
