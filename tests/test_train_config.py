"""Configs compose in-process, unknown keys are rejected, and jobs write only below paths.root."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra.errors import ConfigCompositionException

from carfollow.data import Dataset, Period
from carfollow.train import resolve_drivers, run

from .helpers import compose_train

ROOT = Path(__file__).resolve().parents[1]


def test_compose_and_run_in_tmp_path(tmp_path, tiny_data):
    data = tiny_data
    cfg = compose_train(["model=zero", "data=custom", f"data.path={data}", f"paths.root={tmp_path}/runs", "driver=all"])
    out = tmp_path / "runs" / "job"
    result = run(cfg, out)
    assert set(result["drivers"]) == {"a", "b"}
    assert result["drivers"]["a"]["validation"]["periods"] == 1
    assert (out / "metrics.json").exists() and (out / "config.yaml").exists()
    # A finished job is skipped: metrics.json stays as it was.
    stamp = (out / "metrics.json").stat().st_mtime_ns
    run(cfg, out)
    assert (out / "metrics.json").stat().st_mtime_ns == stamp
    assert result["invocations"] == 1 and result["fit_seconds_all"] == pytest.approx(result["fit_seconds"])


def test_unknown_key_is_an_error():
    with pytest.raises(ConfigCompositionException):
        compose_train(["model=zero", "model.gama=0.5"])
    with pytest.raises(ConfigCompositionException):
        compose_train(["model=zero", "data.pathh=x"])


def test_driver_resolution(tmp_path):
    ds = Dataset([Period(d, "p", "calibration", np.ones(3), np.ones(3), np.ones(3)) for d in ("x", "y", "z")])
    assert resolve_drivers(ds, "all") == ["x", "y", "z"]
    assert resolve_drivers(ds, "y") == ["y"]
    assert resolve_drivers(ds, "2") == ["z"]
    with pytest.raises(KeyError, match="no driver 'w'"):
        resolve_drivers(ds, "w")


def test_cli_writes_only_below_paths_root(tmp_path, tiny_data):
    data = tiny_data
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    cmd = [sys.executable, "-m", "carfollow.train", "model=zero", "data=custom", f"data.path={data}",
           f"paths.root={tmp_path}/out", "driver=a"]
    subprocess.run(cmd, check=True, cwd=cwd, capture_output=True)
    assert list(cwd.iterdir()) == []  # nothing in the working directory
    from carfollow.config import custom_data_name  # data=custom names its folder after the file

    folder = tmp_path / "out" / custom_data_name(str(data)) / "zero" / "driver-a" / "seed-0"
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["drivers"]["a"]["calibration"]["periods"] == 3


@pytest.mark.parametrize("model", ["ddpg_s", "ddpg_v", "ddpg_srt", "ddpg_vrt"])
def test_ddpg_episode_periods_follow_the_data_unless_the_model_sets_them(model):
    from omegaconf import OmegaConf

    from carfollow.train import model_node

    def periods(overrides, kind=None):
        cfg = compose_train([f"model={model}", *overrides] + ([f"++overrides={kind}"] if kind else []))
        return OmegaConf.to_object(model_node(cfg)).periods_per_episode

    assert periods(["data=synthetic"]) == 70                      # the paper's episode
    assert periods(["data=ngsim_i80"]) == 25                      # long pairs: about the paper's steps
    assert periods(["data=ngsim_transfollower"]) == 70
    assert periods(["data=ngsim_i80", "data.episode_periods=40"]) == 40
    assert periods(["data=ngsim_i80", "model.periods_per_episode=60"]) == 60   # the model's own key wins
    # a job's per-kind overrides (as reproduce passes them) detach the node: the data's value still resolves
    assert periods(["data=ngsim_i80"], kind="{ddpg:{episodes:3}}") == 25
    assert periods(["data=ngsim_i80"], kind="{ddpg:{periods_per_episode:10}}") == 10


def test_a_job_composes_the_profile_reproduce_runs():
    """``carfollow.train experiment=tiny`` is the job the tiny pipeline launches: the same settings
    and model (the pipeline passes the data, seeds and per-kind overrides again, as the run may have
    changed them, and they agree)."""
    from carfollow import fingerprint
    from carfollow.pipeline.sweep import Job
    from carfollow.reproduce import _compose
    from carfollow.train import NOT_RESULTS, model_node

    run = _compose("reproduce", ["experiment=tiny"])
    assert run.profile == "tiny"
    launched = compose_train(Job("ddpg_v", "all", (0, 1)).overrides(run))
    alone = compose_train(["experiment=tiny", "model=ddpg_v"])
    assert list(alone.seeds) == [0, 1] and alone.data.synth.drivers == 4 and model_node(alone).episodes == 2
    assert fingerprint.settings(launched, NOT_RESULTS) == fingerprint.settings(alone, NOT_RESULTS)
    assert fingerprint.settings(model_node(launched)) == fingerprint.settings(model_node(alone))
    # a per-driver job of the profile trains the one seed it is given, not the profile's seeds
    one = compose_train(Job("idm", "D01", (1,)).overrides(run))
    assert list(one.seeds) == [] and one.seed == 1 and one.drivers_per_job == 0


def test_a_runs_td3_settings_reach_its_td3_models_only():
    """``overrides.ddpg.policy_delay=3`` in a run of TD3vRT beside DDPG models: the TD3 model reads
    it, the DDPG models (whose config check refuses TD3 keys) train as configured; a run with no
    TD3 model but DDPG ones is refused before any work, as the setting would be read by none (a run
    without DDPG models leaves the kind's settings alone, as it does a profile's)."""
    from carfollow.errors import ConfigError
    from carfollow.reproduce import _compose, check_kind_overrides
    from carfollow.train import model_node

    kind = "++overrides={ddpg:{policy_delay:3,episodes:4}}"
    td3 = model_node(compose_train(["model=td3_vrt", kind]))
    ddpg = model_node(compose_train(["model=ddpg_vrt", kind]))
    assert (td3.policy_delay, td3.episodes) == (3, 4)
    assert (ddpg.policy_delay, ddpg.episodes) == (2, 4)        # the kind's other settings still apply
    check_kind_overrides(_compose("reproduce", ["experiment=tiny", "models=[ddpg_vrt,td3_vrt]", kind]))
    check_kind_overrides(_compose("reproduce", ["experiment=tiny", "models=[ddpg_vrt]",
                                               "++overrides={ddpg:{episodes:4}}"]))
    with pytest.raises(ConfigError, match=r"overrides.ddpg sets policy_delay, which no model.*ddpg_vrt do not"):
        check_kind_overrides(_compose("reproduce", ["experiment=tiny", "models=[ddpg_vrt,idm]", kind]))
    check_kind_overrides(_compose("reproduce", ["experiment=tiny", "models=[idm]", kind]))


@pytest.mark.parametrize("profile", sorted(p.stem for p in (Path(__file__).parents[1] / "conf" / "experiment").glob("*.yaml")))
def test_every_profiles_jobs_compose(profile):
    """Each calibration job of every profile composes as the pipeline launches it (the job composes
    the profile too, so a pipeline key a profile sets must be one the train config carries)."""
    from carfollow.pipeline.sweep import Job
    from carfollow.reproduce import _compose
    from carfollow.train import model_node

    run = _compose("reproduce", [f"experiment={profile}"])
    for model in run.models:
        job = compose_train(Job(model, "all", tuple(run.seeds) or (0,)).overrides(run))
        assert model_node(job).name == model
