"""NNa / NNaRT: supervised fit of a known acceleration law, windows, checkpoints, seeding."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from carfollow.data import Dataset, Period, PeriodBatch
from carfollow.models import FitTask, driver_seed, load_policy
from carfollow.models.nna import MLPPolicy, NNaConfig, fit, observed_windows, train_nets, training_samples
from carfollow.sim import simulate

from .helpers import LinearLaw, law_periods


def state_rows(periods):
    b = PeriodBatch.from_periods(periods, dtype=torch.float32)
    s = torch.stack([b.v_follower, b.v_leader - b.v_follower, b.spacing], dim=-1)[b.mask]
    return s.view(1, -1, 1, 3)


def test_nna_learns_a_known_linear_acceleration_law():
    train = law_periods(6, seed=0)
    net, logs = train_nets([train[:5]], [1], NNaConfig(epochs=150, patience=30, lr=3e-3), holdouts=[train[5:]])
    assert logs[0]["best_holdout_mse"] < 2e-3
    held_out = state_rows(law_periods(3, seed=99))
    with torch.no_grad():
        pred = MLPPolicy(net, 1, 3.0).predict(held_out)[0]
    truth = LinearLaw().act(held_out, None)[0][0]
    assert float(((pred - truth) ** 2).mean()) < 0.02 * float(truth.var())


def test_windows_are_oldest_first_and_repeat_the_first_state():
    p = Period("d", "p", "calibration", np.arange(5.0) + 10, np.arange(5.0), np.arange(5.0) * 2 + 20)
    w = observed_windows(p, history=3)
    assert w.shape == (5, 3, 3)
    np.testing.assert_array_equal(w[0], np.repeat([[0.0, 10.0, 20.0]], 3, axis=0))  # (v, dv, S) at t=0
    np.testing.assert_array_equal(w[4, :, 0], [2.0, 3.0, 4.0])  # speeds t-2 .. t
    x, y = training_samples([p], 3, "derived")
    assert x.shape == (4, 3, 3) and np.allclose(y, 10.0)  # the last step is not a sample


def test_nna_rt_reads_ten_states_through_thirty_inputs():
    periods = law_periods(3, seed=1, n=80)
    cfg = NNaConfig(history=10, hidden=100, epochs=3)
    net, _ = train_nets([periods], [0], cfg)
    assert net.hidden.weight.shape == (1, 30, 100)
    roll = simulate(MLPPolicy(net, 10, 3.0), PeriodBatch.from_periods(periods))
    assert torch.isfinite(roll.spacing).all() and roll.acceleration.abs().max() <= 3.0


def test_drivers_train_independently_and_reproducibly():
    a, b = law_periods(4, seed=2, driver="a", n=120), law_periods(4, seed=3, driver="b", n=90)
    cfg = NNaConfig(epochs=12, patience=3)
    together, logs = train_nets([a[:3], b[:3]], [11, 12], cfg, holdouts=[a[3:], b[3:]])
    alone, logs_a = train_nets([a[:3]], [11], cfg, holdouts=[a[3:]])
    again, _ = train_nets([a[:3], b[:3]], [11, 12], cfg, holdouts=[a[3:], b[3:]])
    for p_together, p_alone, p_again in zip(together.parameters(), alone.parameters(), again.parameters()):
        # same samples, same updates; only the batched products' float rounding may differ
        torch.testing.assert_close(p_together[0], p_alone[0], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(p_together, p_again, rtol=0, atol=0)
    assert logs[0]["best_epoch"] == logs_a[0]["best_epoch"] and logs[0]["epochs"] == logs_a[0]["epochs"]
    other, _ = train_nets([a[:3]], [13], cfg, holdouts=[a[3:]])
    assert not torch.equal(other.hidden.weight, alone.hidden.weight)


def test_fit_writes_checkpoints_that_load_and_skips_finished_drivers(tmp_path):
    data = Dataset(law_periods(3, 4, "a", n=100) + law_periods(3, 5, "b", n=100))
    cfg = NNaConfig(epochs=3)
    task = FitTask(model=cfg, data=data, drivers=["a", "b"], seed=0, out_dir=tmp_path, log_dir=tmp_path / "tb",
                   progress=False)
    paths = fit(task)
    payload = torch.load(paths["b"], weights_only=True)
    assert payload["kind"] == "nna" and payload["state"]["history"] == 1
    policy = load_policy(paths["b"])
    assert isinstance(policy, MLPPolicy) and policy.net.n_models == 1
    roll = simulate(policy, PeriodBatch.from_periods(data.select("b").periods))
    assert torch.isfinite(roll.speed).all()
    assert any((tmp_path / "tb" / "a").iterdir())
    stamp = paths["a"].stat().st_mtime_ns
    fit(task)
    assert paths["a"].stat().st_mtime_ns == stamp


def test_bad_settings_are_clear_errors():
    periods = law_periods(2, 0, n=50)
    with pytest.raises(ValueError, match="target"):
        train_nets([periods], [0], NNaConfig(target="recorded"))


class OppositeLaw(LinearLaw):
    """The known law with its sign flipped: a driver the fit periods' law predicts badly."""

    def act(self, states, memory):
        acc, _ = super().act(states, memory)
        return -acc, None


def relabel(periods, split, first):
    return [replace(p, period=f"p{first + i}", split=split) for i, p in enumerate(periods)]


def acceleration_mse(policy, periods):
    x, y = training_samples(periods, policy.history, "auto")
    with torch.no_grad():
        return float(((policy.predict(torch.as_tensor(x, dtype=torch.float32)[None])[0]
                       - torch.as_tensor(y, dtype=torch.float32)) ** 2).mean())


def test_early_stopping_is_on_the_selection_slice_not_on_validation_or_training(tmp_path):
    """Fit and validation periods follow one law, the selection slice (the last calibration
    period) its opposite: the slice's error rises as training goes on while the others fall, so
    the fit must stop ``patience`` epochs after an early best and keep that epoch."""
    fit_part = relabel(law_periods(3, 1, "a", n=200), "calibration", 0)
    held = relabel(law_periods(1, 2, "a", n=200, law=OppositeLaw()), "calibration", 3)
    val = relabel(law_periods(2, 3, "a", n=200), "validation", 4)
    cfg = NNaConfig(epochs=40, patience=3, batch_size=64, hidden=8)
    task = FitTask(model=cfg, data=Dataset(fit_part + held + val), drivers=["a"], seed=0, out_dir=tmp_path,
                   log_dir=tmp_path / "tb", progress=False, selection_holdout=0.25)
    path = fit(task)["a"]
    log = torch.load(path, weights_only=True)["training"]
    assert log["epochs"] == log["best_epoch"] + cfg.patience < cfg.epochs
    kept = load_policy(path)
    assert acceleration_mse(kept, held) == pytest.approx(log["best_holdout_mse"], rel=1e-5)  # scored on the slice
    # the case disagrees: trained on to the end, the network is better on validation, worse on the slice
    net, full_log = train_nets([fit_part], [driver_seed(0, "a")], cfg)
    assert full_log[0]["epochs"] == cfg.epochs
    last = MLPPolicy(net, cfg.history, cfg.action_bound)
    assert acceleration_mse(last, val) < 0.5 * acceleration_mse(kept, val)
    assert acceleration_mse(last, held) > 1.5 * acceleration_mse(kept, held)
