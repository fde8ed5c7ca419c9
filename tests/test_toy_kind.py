"""A kind added from outside the package (tests/toy_kind.py, through a ``carfollow.models``
entry point) runs the tiny pipeline, its report and the traffic job, with no package file edited."""

import json
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

import carfollow.models as models_pkg
from carfollow.config import register_configs
from carfollow.models import KINDS, load_policy
from carfollow.models.stacking import stack
from carfollow.train import CONF_DIR

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def toy_installed(tmp_path, monkeypatch):
    """The toy kind installed as a package would be: a distribution whose entry point names the
    module, on the path of this process and of the jobs it starts."""
    site = tmp_path / "site"
    dist = site / "carfollow_toy-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: carfollow-toy\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[carfollow.models]\ntoy = tests.toy_kind\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", f"{site}:{ROOT}")
    monkeypatch.setattr(models_pkg, "_loaded", False)
    assert "toy" not in KINDS
    register_configs()  # reads the entry points: the kind and its model config
    assert "toy" in KINDS
    yield
    KINDS.pop("toy", None)
    sys.modules.pop("tests.toy_kind", None)


def test_a_kind_of_another_package_runs_the_pipeline_and_the_traffic_job(tmp_path, toy_installed):
    from carfollow.reproduce import run as reproduce
    from carfollow.traffic.job import run as traffic

    out = tmp_path / "report"
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="reproduce", overrides=["experiment=tiny", f"paths.root={out}", "models=[toy,zero]",
                                                            "seeds=[0]"])
    results = reproduce(cfg, out)
    toy = results["models"]["toy"]
    drivers = sorted(results["styles"])
    assert set(toy["intra"]) == set(drivers) and toy["kind"] == "toy"
    assert set(toy["gains"]) == set(drivers) and len(toy["gains"][drivers[0]]) == 4  # its extra result
    assert "gains" in toy["per_seed"]["0"]
    assert "zero_acceleration" not in results["floors"]  # zero ran as a model: its reference row is left out
    assert any(row["a"] == "toy" for row in results["comparison"]["paired"])
    assert "Toy linear" in (out / "REPORT.md").read_text()  # its label
    assert (out / "runs" / results["data"]["name"] / "toy" / "driver-all" / "seed-0" / "metrics.json").exists()

    # its policies stack into one of M models for the closed loop, with the same actions
    policies = [load_policy(toy["checkpoints"][d]) for d in drivers]
    both = stack(policies)
    assert both is not None and both.n_models == len(drivers)
    states = torch.rand(len(drivers), 5, 1, 3, dtype=torch.float64) * 10
    one_by_one = torch.cat([p.act(states[i:i + 1], None)[0] for i, p in enumerate(policies)])
    assert torch.equal(both.act(states, None)[0], one_by_one)

    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        tcfg = compose("traffic", overrides=[
            f"report={out}", f"paths.root={tmp_path / 'traffic'}", "progress=false",
            "string_stability.speeds=[8.0]", "string_stability.duration=60", "string_stability.warmup=10",
            "string_stability.band=[20.0,40.0]", "string_stability.band_points=2", "string_stability.settle=30",
            "ring.duration=60", "ring.transient=30", "mix.shares=[0.0,1.0]", "mix.densities=[60.0]", "mix.draws=1",
            f"platoon.path={tmp_path / 'platoons'}", "platoon.runs=1", "platoon.seconds=30", "platoon.split=all",
            "platoon.real="])
    res = traffic(tcfg, out)
    assert "toy" in res["models"] and set(res["models"]["toy"]["string_stability"]) == set(drivers)
    assert "toy" in json.loads((out / "traffic.json").read_text())["models"]
