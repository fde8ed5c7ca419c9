"""The Eq. 3 kinematics, pinned by hand, and batching that must not change results."""

import numpy as np
import pytest
import torch

from carfollow.data.dataset import Period, PeriodBatch
from carfollow.sim import evaluate, kinematic_step, simulate
from carfollow.sim.metrics import pooled_rmspe, squared_error_sum


class ConstantAcc:
    """a(t) from a fixed table, per model row: acc[m, t]."""

    history = 1

    def __init__(self, acc):
        self.acc = torch.as_tensor(acc, dtype=torch.float64)
        self.t = 0

    def initial_memory(self, batch_shape, like):
        return torch.zeros(batch_shape, dtype=torch.long)

    def act(self, states, step):
        M, P = states.shape[:2]
        a = self.acc[:, int(step[0, 0])].view(-1, 1).expand(M, P)
        return a.to(states.dtype), step + 1


class LinearPolicy:
    """a = k1 * dv + k2 * (S - 2 v): deterministic, state-dependent, window-aware."""

    def __init__(self, history=1):
        self.history = history

    def initial_memory(self, batch_shape, like):
        return None

    def act(self, states, memory):
        s = states.mean(dim=-2)  # average over the window, so the history matters
        return 0.5 * s[..., 1] + 0.05 * (s[..., 2] - 2.0 * s[..., 0]), None


def period(vl, v0, s0, name="p", driver="d"):
    vl = np.asarray(vl, dtype=float)
    return Period(driver, name, "calibration", vl, np.full_like(vl, v0), np.full_like(vl, s0))


def test_kinematics_match_hand_computation():
    # Leader 10, 11, 12, 12 m/s; follower starts at 10 m/s, 20 m behind; a = 1, -2, 0.5.
    p = period([10.0, 11.0, 12.0, 12.0], 10.0, 20.0)
    batch = PeriodBatch.from_periods([p], dtype=torch.float64)
    roll = simulate(ConstantAcc([[1.0, -2.0, 0.5]]), batch)
    # by hand, dt = 0.1:
    # v: 10 -> 10.1 -> 9.9 -> 9.95
    # dv: 0 -> 0.9 -> 2.1 -> 2.05
    # S: 20 -> 20 + (0 + 0.9)/2*0.1 = 20.045 -> 20.045 + (0.9 + 2.1)/2*0.1 = 20.195
    #    -> 20.195 + (2.1 + 2.05)/2*0.1 = 20.4025
    torch.testing.assert_close(roll.speed[0, 0], torch.tensor([10.0, 10.1, 9.9, 9.95], dtype=torch.float64))
    torch.testing.assert_close(roll.rel_speed[0, 0], torch.tensor([0.0, 0.9, 2.1, 2.05], dtype=torch.float64))
    torch.testing.assert_close(roll.spacing[0, 0], torch.tensor([20.0, 20.045, 20.195, 20.4025], dtype=torch.float64))
    torch.testing.assert_close(roll.acceleration[0, 0], torch.tensor([1.0, -2.0, 0.5, 0.0], dtype=torch.float64))


def test_speed_clamped_at_zero_and_collision_detected():
    # Follower at 1 m/s brakes at 3 m/s^2: speed would go negative at step 4.
    p = period([0.0] * 6, 1.0, 0.12)
    roll = simulate(ConstantAcc([[-3.0] * 5]), PeriodBatch.from_periods([p], dtype=torch.float64))
    assert (roll.speed >= 0).all()
    torch.testing.assert_close(roll.speed[0, 0, :5], torch.tensor([1.0, 0.7, 0.4, 0.1, 0.0], dtype=torch.float64))
    # dv = -v; S: 0.12 -> 0.12 - (1 + .7)/2*.1 = 0.035 -> 0.035 - (.7+.4)/2*.1 = -0.02 (collision at step 2)
    assert bool(roll.collided[0, 0])
    assert int(roll.collision_step[0, 0]) == 2


def test_kinematic_step_is_what_simulate_uses():
    v, dv, s = torch.tensor([5.0]), torch.tensor([1.0]), torch.tensor([10.0])
    v1, dv1, s1 = kinematic_step(v, dv, s, torch.tensor([6.5]), torch.tensor([2.0]))
    assert float(v1) == pytest.approx(5.2)
    assert float(dv1) == pytest.approx(1.3)
    assert float(s1) == pytest.approx(10.0 + 0.5 * (1.0 + 1.3) * 0.1)


@pytest.mark.parametrize("history", [1, 10])
def test_batched_equals_period_by_period(history):
    rng = np.random.default_rng(0)
    periods = []
    for i, n in enumerate([37, 80, 55]):
        vl = np.clip(10 + np.cumsum(rng.normal(0, 0.05, n)), 0, None)
        periods.append(Period("d", f"p{i}", "calibration", vl, vl + rng.normal(0, 0.3, n), 15 + rng.normal(0, 1, n)))
    policy = LinearPolicy(history)
    batched = simulate(policy, PeriodBatch.from_periods(periods, dtype=torch.float64))
    for i, p in enumerate(periods):
        alone = simulate(policy, PeriodBatch.from_periods([p], dtype=torch.float64))
        n = len(p)
        torch.testing.assert_close(batched.spacing[0, i, :n], alone.spacing[0, 0])
        torch.testing.assert_close(batched.speed[0, i, :n], alone.speed[0, 0])
    # Pooled metrics ignore padding and t = 0: recompute from the unpadded per-period results.
    sim = np.concatenate([batched.spacing[0, i, 1:len(p)].numpy() for i, p in enumerate(periods)])
    obs = np.concatenate([p.spacing[1:] for p in periods])
    expected = np.sqrt(((sim - obs) ** 2).sum() / (obs ** 2).sum())
    assert float(evaluate(batched)["spacing_rmspe"][0]) == pytest.approx(expected, rel=1e-9)


def test_models_dimension_and_per_model_data():
    # Two "models" with different constant accelerations, each on its own periods (stacked).
    pa = [period([10.0] * 20, 10.0, 20.0, "a1"), period([10.0] * 12, 10.0, 25.0, "a2")]
    pb = [period([8.0] * 15, 8.0, 15.0, "b1")]
    batch = PeriodBatch.stack([pa, pb], dtype=torch.float64)
    assert batch.v_leader.shape == (2, 2, 20)
    policy = ConstantAcc([[0.5] * 19, [-0.5] * 19])
    roll = simulate(policy, batch, n_models=2)
    alone_b = simulate(ConstantAcc([[-0.5] * 19]), PeriodBatch.from_periods(pb, dtype=torch.float64))
    torch.testing.assert_close(roll.spacing[1, 0, :15], alone_b.spacing[0, 0])
    m = evaluate(roll)
    assert m["periods"].tolist() == [2, 1]  # the padding period of model 1 does not count


def test_gradients_flow_through_the_simulation():
    p = period(list(np.linspace(10, 12, 30)), 10.0, 20.0)
    gain = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)

    class Gain:
        history = 1

        def initial_memory(self, batch_shape, like):
            return None

        def act(self, states, memory):
            return gain * states[..., -1, 1], None

    roll = simulate(Gain(), PeriodBatch.from_periods([p], dtype=torch.float64), grad=True)
    loss = pooled_rmspe(roll.spacing, roll.observed.spacing, roll.mask).sum()
    loss.backward()
    assert gain.grad is not None and torch.isfinite(gain.grad) and gain.grad != 0


def test_rmspe_is_pooled_not_averaged():
    # t = 0 (first column) is left out: the rollout starts from the observation there
    sim = torch.tensor([[[7.0, 1.0, 1.0], [3.0, 10.0, 0.0]]])
    obs = torch.tensor([[[7.0, 2.0, 2.0], [5.0, 10.0, 10.0]]])
    mask = torch.ones_like(sim, dtype=torch.bool)
    # pooled: sqrt((1 + 1 + 0 + 100) / (4 + 4 + 100 + 100))
    assert float(pooled_rmspe(sim, obs, mask)) == pytest.approx(np.sqrt(102 / 208))
    # per period: the second period's error alone, sqrt(100 / 200)
    np.testing.assert_allclose(pooled_rmspe(sim, obs, mask, dims=(-1,)).numpy(),
                               [[np.sqrt(2 / 8), np.sqrt(100 / 200)]], rtol=1e-6)


def test_all_zero_observation_is_nan_with_a_warning_not_inf():
    from carfollow.sim.metrics import UndefinedMetricWarning

    # the second period stands still after t = 0; its t = 0 speed (3 m/s) does not count
    sim = torch.tensor([[[5.0, 4.0, 4.0], [3.0, 0.5, 0.0]]])
    obs = torch.tensor([[[5.0, 5.0, 5.0], [3.0, 0.0, 0.0]]])
    mask = torch.ones_like(sim, dtype=torch.bool)
    with pytest.warns(UndefinedMetricWarning, match="1 RMSPE value"):
        per_period = pooled_rmspe(sim, obs, mask, dims=(-1,))
    assert per_period[0, 0] == pytest.approx(np.sqrt(2 / 50)) and torch.isnan(per_period[0, 1])
    # pooled with a moving period, the standing one's error counts in the numerator only
    assert float(pooled_rmspe(sim, obs, mask)) == pytest.approx(np.sqrt(2.25 / 50))
    # padding periods (lengths 0) are undefined too, but only real periods are warned about
    roll_periods = [period(np.zeros(6), 0.0, 10.0, name="stand"), period(np.full(9, 8.0), 8.0, 12.0, name="move")]
    stacked = PeriodBatch.stack([roll_periods, roll_periods[1:]], dtype=torch.float64)
    roll = simulate(LinearPolicy(), stacked, n_models=2)
    with pytest.warns(UndefinedMetricWarning, match="^1 speed RMSPE"):
        m = evaluate(roll, per_period=True)
    assert torch.isnan(m["speed_rmspe"][0, 0]) and torch.isfinite(m["speed_rmspe"][0, 1])
    assert torch.isfinite(m["spacing_rmspe"][0]).all()


@pytest.mark.parametrize("block", [1, 3, 64])
def test_squared_error_sum_is_the_pooled_rmspe_numerator(block):
    periods = [period(10 + np.sin(np.arange(n) * 0.3), 9.0, 15.0, name=f"p{i}") for i, n in enumerate((7, 12, 5))]
    batch = PeriodBatch.from_periods(periods, dtype=torch.float64)
    policy = LinearPolicy()
    policy.models_innermost = True  # (time, period, model) storage, the fast order for the sums
    roll = simulate(policy, batch, n_models=4)
    num = squared_error_sum(roll.spacing, batch.spacing, batch.mask, block=block)
    den = (batch.spacing[:, 1:] ** 2 * batch.mask[:, 1:]).sum()  # the RMSPE leaves t = 0 out
    np.testing.assert_allclose(torch.sqrt(num / den).numpy(),
                               pooled_rmspe(roll.spacing, roll.observed.spacing, roll.mask).numpy(), rtol=1e-12)
    # any layout: a contiguous (M, P, T) copy gives the same sums
    np.testing.assert_allclose(squared_error_sum(roll.spacing.contiguous(), batch.spacing, batch.mask).numpy(),
                               num.numpy(), rtol=1e-12)


def test_squared_error_sum_does_not_depend_on_the_batching():
    # a GA population is simulated in chunks: a model's sum must be bitwise the same at any position
    g = torch.Generator().manual_seed(0)
    sim = torch.rand(37, 5, 90, generator=g) * 20  # odd M, P
    obs = torch.rand(5, 90, generator=g) * 20
    mask = torch.rand(5, 90, generator=g) > 0.2
    full = squared_error_sum(sim, obs, mask)
    for lo, hi in ((0, 1), (3, 20), (17, 37), (5, 6)):
        part = squared_error_sum(sim[lo:hi].permute(2, 1, 0).contiguous().permute(2, 1, 0), obs, mask)
        assert torch.equal(part, full[lo:hi]), (lo, hi)


@pytest.mark.parametrize("history", [1, 3])
@pytest.mark.parametrize("per_model", [False, True])
def test_storage_order_does_not_change_results(history, per_model):
    periods = [period(10 + np.sin(np.arange(n) * 0.3), 9.0, 15.0 - i, name=f"p{i}") for i, n in enumerate((9, 4, 6))]
    batch = PeriodBatch.from_periods(periods, dtype=torch.float32)
    if per_model:  # (M, P, T) data, one row of periods per model
        batch = PeriodBatch(*(torch.stack([getattr(batch, f)] * 2) for f in PeriodBatch._fields()))
    rolls = []
    for inner in (False, True):
        policy = LinearPolicy(history)
        policy.models_innermost = inner
        rolls.append(simulate(policy, batch, n_models=2))
    for f in ("speed", "rel_speed", "spacing", "acceleration", "collided", "collision_step"):
        assert torch.equal(getattr(rolls[0], f), getattr(rolls[1], f)), f
