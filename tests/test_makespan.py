"""The makespan planner: LPT list scheduling over measured job costs, and the plans it makes."""

import json
import math
from pathlib import Path

import pytest

from carfollow import makespan as M

ROOT = Path(__file__).resolve().parents[1]


def test_lpt_is_longest_first_onto_the_first_free_core():
    jobs = [("a", 7.0), ("b", 5.0), ("c", 4.0), ("d", 3.0), ("e", 3.0)]
    # 2 cores: 7 | 5, then 4 -> core 2 (9), 3 -> core 1 (10), 3 -> core 2 (12)
    assert M.lpt(jobs, 2) == 12.0
    assert M.lpt(jobs, 5) == M.lpt(jobs, 100) == 7.0  # one job each: the longest
    assert M.lpt(jobs, 1) == 22.0


def test_a_plan_splits_batched_kinds_and_repeats_per_driver_jobs_per_seed():
    measured = [M.JobCost("ddpg_v", "ddpg", 4, 1, 40.0), M.JobCost("idm", "idm", 1, 1, 3.0),
                M.JobCost("idm", "idm", 1, 1, 5.0), M.JobCost("loess", "loess", 1, 1, 1.0)]
    same = M.plan(measured)
    assert sorted(s for _, s in same) == [1.0, 3.0, 5.0, 40.0]
    three = M.plan(measured, seeds=3, drivers_per_job=3)
    ddpg = [s for label, s in three if label.startswith("ddpg_v")]
    assert sorted(ddpg) == [10.0] * 3 + [30.0] * 3  # blocks of 3 and 1 drivers, 10 s an agent, 3 seeds
    assert sorted(s for label, s in three if label.startswith("idm")) == [3.0] * 3 + [5.0] * 3
    assert [s for label, s in three if label.startswith("loess")] == [1.0]  # seed-free: once
    together = M.plan(measured, seeds=3)
    assert [s for label, s in together if label.startswith("ddpg_v")] == [120.0]  # one job, 12 agents
    # a one-agent job charged 3x its share, the measured size (4 agents) 1x
    small = M.plan(measured, seeds=1, drivers_per_job=1, small_job_factor=3.0)
    assert [s for label, s in small if label.startswith("ddpg_v")] == [30.0] * 4
    # a run measured with 3 seeds planned with one: the first seed's per-driver jobs
    measured3 = [M.JobCost("ddpg_v", "ddpg", 4, 3, 120.0)] + [M.JobCost("idm", "idm", 1, 1, t) for t in (3, 5, 3, 5, 3, 5)]
    one = M.plan(measured3, measured_seeds=3, seeds=1)
    assert sorted(s for _, s in one) == [3.0, 5.0, 40.0]


def _job(folder: Path, metrics: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.json").write_text(json.dumps(metrics))


def test_read_report_takes_every_job_once_and_the_ledgers_stages(tmp_path):
    runs = tmp_path / "runs" / "synthetic"
    d = {"a": {}, "b": {}}
    _job(runs / "ddpg_v" / "driver-all" / "seeds-0-1", {
        "model": "ddpg_v", "kind": "ddpg", "seeds": [0, 1], "per_seed": {
            "0": {"fit_seconds": 5.0, "fit_seconds_all": 6.0, "fit_drivers": 2, "drivers": d},
            "1": {"fit_seconds": 5.0, "fit_seconds_all": 6.0, "fit_drivers": 2, "drivers": d}}})
    for s in (0, 1):  # each seed's own file inside the job: not a job of its own
        _job(runs / "ddpg_v" / "driver-all" / "seeds-0-1" / f"seed-{s}", {"model": "ddpg_v", "kind": "ddpg",
                                                                          "fit_seconds": 5.0, "drivers": d})
    for drv in ("a", "b"):
        for s in (0, 1):
            _job(runs / "idm" / f"driver-{drv}" / f"seed-{s}", {"model": "idm", "kind": "idm", "fit_seconds": 2.0,
                                                                "fit_drivers": 1, "drivers": {drv: {}}})
    (tmp_path / "stages").mkdir()
    (tmp_path / "stages" / "timings.json").write_text(json.dumps({"seconds": {"data": 1.0, "calibrate": 99.0,
                                                                              "validate": 2.0, "report": 0.5}}))
    (tmp_path / "stages" / "run.json").write_text(json.dumps({"settings": {"seeds": [0, 1]}}))
    jobs, stages = M.read_report(tmp_path)
    assert sorted((j.model, j.drivers, j.seeds, j.seconds) for j in jobs) == \
        [("ddpg_v", 2, 2, 12.0)] + [("idm", 1, 1, 2.0)] * 4
    assert M.run_seeds(tmp_path) == 2 and stages["validate"] == 2.0
    rows = M.table(M.plan(jobs, 2), stages, [1, 2])
    assert rows[0]["calibrate_s"] == 20.0 and rows[0]["total_s"] == 23.5  # 12 + 4 x 2, plus 1 + 2 + 0.5
    assert rows[1]["calibrate_s"] == 12.0 and math.isinf(rows[-1]["cores"])
    with pytest.raises(FileNotFoundError, match="no job's metrics.json"):
        M.read_report(tmp_path / "nothing")


def test_the_third_full_runs_costs_give_back_its_measured_wall_time(capsys):
    """The CSV of the documented third full run, scheduled on its 2 cores, gives its 2 h 43 min
    (2 h 26 min 50 s of calibrate measured; the planner: 2 h 25 min)."""
    jobs, stages = M.read_jobs_csv(ROOT / "experiments" / "full_run3_jobs.csv")
    calibrate = M.lpt(M.plan(jobs), 2)
    assert abs(calibrate - (2 * 3600 + 26 * 60 + 50)) < 0.02 * calibrate
    assert M.main(["--jobs", str(ROOT / "experiments" / "full_run3_jobs.csv"), "--seeds", "3", "--drivers-per-job",
                   "1", "--cores", "2", "256"]) == 0
    out = capsys.readouterr().out
    assert "500 calibration jobs" in out and "critical path: the longest job, ddpg_vrt" in out
