"""IDM parameters pinned at a bound are reported (log, checkpoint, metrics.json, report), and the
real-data report section computes spacing MSE and collisions the way FollowNet reports them."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from carfollow.data import Dataset, Period, PeriodBatch
from carfollow.models import FitTask, load_checkpoint
from carfollow.models.calibrate_ga import fit_idm
from carfollow.models.idm import LOWER, UPPER, IDMConfig, params_at_bounds
from carfollow.report.writer import FOLLOWNET_NGSIM, bounds_md, real_data_md
from carfollow.sim import simulate
from carfollow.sim.metrics import evaluate, summarize

from .helpers import known_idm_periods


def test_params_at_bounds_uses_one_percent_of_the_range():
    lo, hi = [1.0, 0.1, 0.1, 0.1, 1.0, 0.1], [41.7, 5.0, 5.0, 5.0, 10.0, 10.0]
    # v0 0.4 below its upper bound (1 % of 40.7 is 0.407); beta 0.1 above 1 (1 % of 9 = 0.09): not flagged
    hits = params_at_bounds([41.3, 1.5, 1.0, 1.0, 1.1, 0.1], lo, hi)
    assert hits == [{"param": "v0", "value": 41.3, "bound": "upper", "limit": 41.7},
                    {"param": "s0", "value": 0.1, "bound": "lower", "limit": 0.1}]
    assert params_at_bounds([20.0, 1.5, 1.0, 1.0, 4.0, 2.0], lo, hi) == []
    assert params_at_bounds([41.3, 1.5, 1.0, 1.0, 4.0, 2.0], lo, hi, margin=0.005) == []


def test_idm_defaults_are_the_documented_bounds():
    cfg = IDMConfig()
    assert (cfg.lower, cfg.upper, cfg.bound_margin) == (list(LOWER), list(UPPER), 0.01)
    assert list(UPPER) == [41.7, 5.0, 5.0, 5.0, 10.0, 10.0] and list(LOWER) == [1.0, 0.1, 0.1, 0.1, 1.0, 0.1]


def test_a_pinned_parameter_is_logged_and_stored(tmp_path, caplog):
    # followers cruise at ~10-18 m/s: a desired speed capped at 6 m/s must end at its upper bound
    data = Dataset(known_idm_periods(n_periods=2, driver="a"))
    upper = [6.0, 5.0, 5.0, 5.0, 10.0, 10.0]
    # (a token GA gets within 3 % of the range of it; the margin is a config key)
    cfg = IDMConfig(population=20, max_generations=5, stall_generations=5, runs=1, upper=upper, bound_margin=0.05)
    task = FitTask(model=cfg, data=data, drivers=["a"], seed=0, out_dir=tmp_path, log_dir=tmp_path / "tb",
                   progress=False)
    with caplog.at_level(logging.WARNING):
        paths = fit_idm(task)
    payload = load_checkpoint(paths["a"])
    hits = payload["diagnostics"]["at_bounds"]
    v0 = float(payload["state"]["params"][0, 0])
    assert {"param": "v0", "value": v0, "bound": "upper", "limit": 6.0} in hits
    assert any("v0" in r.getMessage() and "upper bound 6" in r.getMessage() and "within 5 %" in r.getMessage()
               for r in caplog.records)
    results = {"models": {"idm": {"diagnostics": {"a": payload["diagnostics"]}}}}
    assert f"- IDM, driver a: v0 = {v0:.4g} at its upper bound 6" in bounds_md(results)
    assert bounds_md({"models": {"idm": {"diagnostics": {}}}}) == ""


def _periods(n, length, seed):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        vl = 10 + rng.normal(0, 0.3, length).cumsum() * 0.1
        out.append(Period("d", f"p{i}", "validation", vl, vl.copy(), np.full(length, 20.0)))
    return out


class Brake:
    """Constant -0.5 m/s^2: a spacing error that grows with time, so long periods weigh more."""

    history = 1

    def initial_memory(self, batch_shape, like):
        return None

    def act(self, states, memory):
        return torch.full(states.shape[:-2], -0.5, dtype=states.dtype), None


def test_pooled_spacing_mse_is_the_per_sample_mean_over_every_validation_sample():
    """Two drivers with different numbers of samples: the report's MSE is the mean over all
    samples pooled (FollowNet), not the mean of the drivers' MSEs."""
    groups = [_periods(2, 30, 0), _periods(3, 80, 1)]
    per_driver, errors = {}, []
    for k, g in enumerate(groups):
        roll = simulate(Brake(), PeriodBatch.from_periods(g, dtype=torch.float64))
        per_driver[f"d{k}"] = summarize(evaluate(roll))[0]
        errors.append(((roll.spacing[0] - roll.observed.spacing) ** 2)[roll.observed.mask].flatten())
    pooled = float(torch.cat(errors).mean())
    assert per_driver["d0"]["samples"] == 60 and per_driver["d1"]["samples"] == 240
    assert abs(pooled - np.mean([s["spacing_mse"] for s in per_driver.values()])) > 1.0  # they differ
    per_driver["d1"]["collisions"] = 1  # collisions: summed over the drivers' validation periods
    results = {"models": {"idm": {"intra": per_driver}}}
    table = real_data_md(results)
    row = next(ln for ln in table.splitlines() if ln.startswith("| IDM |"))
    assert row == f"| IDM | {pooled:.2f} | 200.00 | 1/5 |"
    # several seeds: the mean over seeds [lowest, highest], counts per seed
    other = {d: {**v, "spacing_mse": v["spacing_mse"] + 2.0, "collisions": 0} for d, v in per_driver.items()}
    results = {"models": {"idm": {"intra": per_driver, "per_seed": {"0": {"intra": per_driver}, "1": {"intra": other}}}}}
    row = next(ln for ln in real_data_md(results).splitlines() if ln.startswith("| IDM |"))
    assert row == f"| IDM | {pooled + 1:.2f} [{pooled:.2f}, {pooled + 2:.2f}] | 100.00 [0.00, 200.00] | 1/5, 0/5 |"
    # a kind without a seed (Loess) holds the same checkpoints under every seed: one value, one count
    same = {"intra": per_driver, "checkpoints": {"d0": "loess-d0.pt", "d1": "loess-d1.pt"}}
    results = {"models": {"loess": {"intra": per_driver, "per_seed": {"0": same, "1": same, "2": same}}}}
    row = next(ln for ln in real_data_md(results).splitlines() if ln.startswith("| Loess |"))
    assert row == f"| Loess | {pooled:.2f} | 200.00 | 1/5 |"
    for name, (mse, coll) in FOLLOWNET_NGSIM.items():
        assert f"| {name} | {mse:.2f} | {coll:.2f} |" in table
    assert "calibration (training) split is larger" in table


@pytest.mark.parametrize("name,expected", [("GHR", (62.18, 0.0)), ("LSTM", (23.86, 17.30)), ("NN", (29.00, 3.46))])
def test_follownet_reference_is_as_published(name, expected):
    assert FOLLOWNET_NGSIM[name] == expected
