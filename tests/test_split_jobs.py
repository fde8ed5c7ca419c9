"""A batched kind's drivers split into jobs of ``drivers_per_job`` (for a cluster) give each driver
the result of the unsplit job; the pipeline submits a cluster launcher's sweeps together."""

import subprocess
import sys

import numpy as np
import pytest

from carfollow.errors import ConfigError
from carfollow.pipeline import sweep
from carfollow.train import run

from .helpers import TINY_DDPG, compose_custom, periods_of, write_csv

MODELS = {"ddpg_v": ["model=ddpg_v", "model.episodes=2", *TINY_DDPG], "nna": ["model=nna", "model.epochs=3"],
          "rnn": ["model=rnn", "model.epochs=2"]}


@pytest.mark.parametrize("model", sorted(MODELS))
def test_blocks_of_drivers_equal_the_unsplit_job(tmp_path, model):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b", "c"], gaps=[12.0, 15.0, 20.0]))
    whole = run(compose_custom(data, tmp_path / "runs", *MODELS[model]), tmp_path / "whole")
    parts = {}
    for block in range(2):  # drivers a, b | c
        got = run(compose_custom(data, tmp_path / "runs", *MODELS[model], "drivers_per_job=2", f"driver_block={block}"),
                  tmp_path / f"block{block}")
        parts.update(got["drivers"])
    assert list(parts) == ["a", "b", "c"]
    for d in parts:
        for split in ("calibration", "validation"):
            a, b = whole["drivers"][d][split], parts[d][split]
            if model == "ddpg_v":  # per-driver streams: bitwise
                assert a == b, (d, split)
            else:  # one batched matrix product per step: equal to float rounding
                np.testing.assert_allclose(b["spacing_rmspe"], a["spacing_rmspe"], rtol=1e-5)


def test_a_block_past_the_last_driver_or_with_one_driver_is_an_error(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b", "c"]))
    with pytest.raises(ConfigError, match=r"driver_block=2: 3 drivers in blocks of 2 are blocks 0\.\.1"):
        run(compose_custom(data, tmp_path / "runs", "model=zero", "drivers_per_job=2", "driver_block=2"), tmp_path / "x")
    with pytest.raises(ConfigError, match="splits driver=all into blocks"):
        run(compose_custom(data, tmp_path / "runs", "model=zero", "drivers_per_job=2", "driver=a"), tmp_path / "y")


def test_job_folders_of_blocks_follow_the_train_config(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b", "c"]))
    cfg = compose_custom(data, tmp_path / "runs", "model=zero", "drivers_per_job=2", "driver_block=1")
    from hydra import compose, initialize_config_dir

    from carfollow.train import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        hc = compose(config_name="train", overrides=[f"data.path={data}", "data=custom", f"paths.root={tmp_path}/runs",
                                                     "model=zero", "drivers_per_job=2", "driver_block=1"],
                     return_hydra_config=True)
    job = sweep.Job("zero", "all", (0,), per_job=2, block=1)
    assert str(job.folder(tmp_path / "runs", cfg.data.name)) == hc.hydra.run.dir
    assert job.folder(tmp_path / "runs", "x").parts[-2] == "driver-all-2x1"
    assert sweep.Job("zero", "all", (0,)).folder(tmp_path, "x").parts[-2] == "driver-all"  # unsplit: as before


def test_cluster_sweeps_run_side_by_side(tmp_path):
    """Two commands in one run_in_groups call overlap in time (a cluster launcher's sweeps)."""
    stamp = tmp_path / "log"
    code = ("import sys, time; open(sys.argv[1], 'a').write(f'start {sys.argv[2]}\\n'); time.sleep(1.5); "
            "open(sys.argv[1], 'a').write(f'end {sys.argv[2]}\\n')")
    sweep.run_in_groups([[sys.executable, "-c", code, str(stamp), n] for n in ("1", "2")])
    lines = stamp.read_text().split("\n")
    assert lines[:2] == ["start 1", "start 2"] or lines[:2] == ["start 2", "start 1"], lines
    with pytest.raises(subprocess.CalledProcessError):
        sweep.run_in_groups([[sys.executable, "-c", "pass"], [sys.executable, "-c", "raise SystemExit(4)"]])


def test_the_pipeline_splits_batched_kinds_only(tmp_path, monkeypatch):
    """calibrate_stage with drivers_per_job: the batched kinds' jobs are blocks, IDM's stay per driver,
    and with a cluster launcher every sweep goes to one run_in_groups call."""
    from hydra import compose, initialize_config_dir

    from carfollow import reproduce
    from carfollow.data import Dataset
    from carfollow.train import CONF_DIR

    calls = []
    monkeypatch.setattr(sweep, "run_in_groups", lambda cmds, env=None, grace=10.0: calls.append(cmds))
    monkeypatch.setattr(sweep, "collect", lambda jobs, runs, name: {})
    ds = Dataset(periods_of(["a", "b", "c", "d", "e"]))
    for launcher, n_calls in (("slurm", 1), ("basic", 2)):
        calls.clear()
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose(config_name="reproduce", overrides=["experiment=tiny", "models=[ddpg_v,idm]", f"launcher={launcher}",
                                                           "drivers_per_job=2", f"paths.root={tmp_path}"])
        reproduce.calibrate_stage(cfg, ds, tmp_path / "runs")
        assert len(calls) == n_calls and sum(len(c) for c in calls) == 2
        cmds = [c for batch in calls for c in batch]
        ddpg = next(c for c in cmds if "model=ddpg_v" in c)
        idm = next(c for c in cmds if "model=idm" in c)
        assert "drivers_per_job=2" in ddpg and "driver_block=0,1,2" in ddpg and "driver=all" in ddpg
        # per-driver jobs say they are not split (a profile's drivers_per_job is the run's, not theirs)
        assert "drivers_per_job=0" in idm and "driver=a,b,c,d,e" in idm
