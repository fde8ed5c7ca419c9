"""RNN baseline: gradients through the simulator, a decreasing Eq. C.3 loss, checkpoints, seeding."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from carfollow.data import Dataset, Period, PeriodBatch
from carfollow.models import FitTask, driver_seed, load_policy
from carfollow.models.nets import generators
from carfollow.models.rnn import RNNConfig, RNNNet, RNNPolicy, clip_per_model, fit, spacing_loss, train_rnns
from carfollow.sim import simulate

from .helpers import Law, leader_profile, linear_law_periods


def test_gradient_flows_through_the_simulated_trajectory():
    net = RNNNet(2, 8, generators([0, 1]))
    batch = PeriodBatch.stack([linear_law_periods(2, 0, n=40), linear_law_periods(2, 1, n=40)])
    roll = simulate(RNNPolicy(net, 3.0), batch, n_models=2, grad=True)
    loss = spacing_loss(roll, 0.1)
    assert loss.shape == (2,)
    loss[0].backward()
    for p in net.parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all()
        assert p.grad[0].abs().sum() > 0  # model 0's weights move its spacing...
        assert p.grad[1].abs().sum() == 0  # ...and nothing of model 1


def test_per_model_clipping_leaves_each_model_its_own_scale():
    w = torch.nn.Parameter(torch.zeros(2, 3))
    w.grad = torch.tensor([[3.0, 4.0, 0.0], [0.3, 0.4, 0.0]])
    norms = clip_per_model([w], 1.0)
    torch.testing.assert_close(norms, torch.tensor([5.0, 0.5]))
    torch.testing.assert_close(w.grad, torch.tensor([[0.6, 0.8, 0.0], [0.3, 0.4, 0.0]]))


def test_training_lowers_the_spacing_loss():
    data = linear_law_periods(6, seed=3)
    cfg = RNNConfig(hidden=16, epochs=25, batch_periods=3, lr=3e-3)
    net0 = RNNNet(1, 16, generators([7]))
    batch = PeriodBatch.from_periods(data)
    before = float(spacing_loss(simulate(RNNPolicy(net0, 3.0), batch), 0.1)[0])
    net, logs = train_rnns([data], [7], cfg)
    after = float(spacing_loss(simulate(RNNPolicy(net, 3.0), batch), 0.1)[0])
    assert logs[0]["epochs"] == 25
    assert after < 0.5 * before, (before, after)


def test_fit_is_reproducible_and_round_trips(tmp_path):
    data = Dataset(linear_law_periods(4, 4, "a", n=60) + linear_law_periods(4, 5, "b", n=70))
    cfg = RNNConfig(hidden=8, epochs=3, batch_periods=2)

    def run(out):
        task = FitTask(model=cfg, data=data, drivers=["a", "b"], seed=1, out_dir=out, log_dir=out / "tb",
                       progress=False)
        return fit(task)

    first, second = run(tmp_path / "one"), run(tmp_path / "two")
    for d in ("a", "b"):
        s1 = torch.load(first[d], weights_only=True)["state"]["net"]
        s2 = torch.load(second[d], weights_only=True)["state"]["net"]
        assert all(torch.equal(s1[k], s2[k]) for k in s1)
    policy = load_policy(first["a"])
    assert isinstance(policy, RNNPolicy) and policy.net.n_models == 1 and policy.net.hidden == 8
    roll = simulate(policy, PeriodBatch.from_periods(data.select("a").periods))
    assert torch.isfinite(roll.spacing).all() and roll.acceleration.abs().max() <= 3.0
    assert any((tmp_path / "one" / "tb" / "b").iterdir())


def law_periods(n_periods, seed, split, first, law, n=150):
    rng = np.random.default_rng(seed)
    stubs = []
    for i in range(n_periods):
        v = leader_profile(rng, n)
        stubs.append(Period("a", f"p{first + i}", split, v, np.full(n, v[0]), np.full(n, 5 + 1.5 * v[0] + rng.uniform(-3, 5))))
    roll = simulate(law, PeriodBatch.from_periods(stubs, dtype=torch.float64))
    return [replace(p, v_follower=roll.speed[0, i].numpy().copy(), spacing=roll.spacing[0, i].numpy().copy())
            for i, p in enumerate(stubs)]


def loss_on(policy, periods):
    with torch.no_grad():
        return float(spacing_loss(simulate(policy, PeriodBatch.from_periods(periods)), 0.1)[0])


def test_early_stopping_is_on_the_selection_slice_not_on_validation_or_training(tmp_path):
    """Fit and validation periods follow one law, the selection slice (the last calibration
    period) its opposite: the fit must stop ``patience`` epochs after the slice's best epoch,
    long before the validation loss stops falling, and keep that epoch."""
    fit_part = law_periods(3, 1, "calibration", 0, Law(0.5, 0.08))
    held = law_periods(1, 2, "calibration", 3, Law(-0.5, -0.08))
    val = law_periods(2, 3, "validation", 4, Law(0.5, 0.08))
    cfg = RNNConfig(hidden=8, epochs=30, patience=3, batch_periods=0, lr=3e-3)
    task = FitTask(model=cfg, data=Dataset(fit_part + held + val), drivers=["a"], seed=0, out_dir=tmp_path,
                   log_dir=tmp_path / "tb", progress=False, selection_holdout=0.25)
    path = fit(task)["a"]
    log = torch.load(path, weights_only=True)["training"]
    assert log["epochs"] == log["best_epoch"] + cfg.patience < cfg.epochs
    kept = load_policy(path)
    assert loss_on(kept, held) == pytest.approx(log["best_holdout_loss"], rel=1e-4)  # scored on the slice
    # the case disagrees: trained on to the end, the RNN is better on validation, worse on the slice
    net, full_log = train_rnns([fit_part], [driver_seed(0, "a")], cfg)
    assert full_log[0]["epochs"] == cfg.epochs
    last = RNNPolicy(net, cfg.action_bound)
    assert loss_on(last, val) < 0.5 * loss_on(kept, val)
    assert loss_on(last, held) > 2 * loss_on(kept, held)
