"""IDM (Eq. 1-2) by hand, its GA calibration recovering a known driver, and the checkpoint path."""

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from carfollow.data import Dataset, Period, PeriodBatch
from carfollow.models import FitTask, load_checkpoint, load_policy
from carfollow.models.calibrate_ga import SpacingObjective, calibrate, fit_idm, length_buckets, stalled
from carfollow.models.idm import PARAM_NAMES, IDMConfig, IDMPolicy
from carfollow.sim import simulate
from carfollow.sim import simulator as sim_module
from carfollow.sim.metrics import evaluate

from .helpers import leader_profile

TRUE = (18.0, 1.4, 1.3, 1.8, 4.0, 2.5)  # v0, T, a_max, b_comf, beta, s0


def idm_by_hand(v, dv, S, v0, T, a, b, beta, s0):
    desired = s0 + max(0.0, v * T - v * dv / (2.0 * math.sqrt(a * b)))
    return a * (1.0 - (v / v0) ** beta - (desired / S) ** 2)


def states(*rows):
    return torch.tensor(rows, dtype=torch.float64).view(1, len(rows), 1, 3)


def test_policy_matches_hand_computation_of_eq_1_2():
    params = (20.0, 1.5, 1.2, 2.0, 4.0, 2.0)
    # closing in (dv < 0), opening (dv > 0: max(0, .) clips s*), and a stopped follower
    rows = [(12.0, -1.5, 25.0), (10.0, 8.0, 30.0), (0.0, 0.0, 5.0)]
    acc, memory = IDMPolicy(torch.tensor([params])).act(states(*rows), None)
    assert memory is None and acc.shape == (1, 3)
    expected = [idm_by_hand(*r, *params) for r in rows]
    torch.testing.assert_close(acc[0], torch.tensor(expected, dtype=torch.float64))
    assert expected[1] == pytest.approx(1.2 * (1 - (10 / 20) ** 4 - (2.0 / 30.0) ** 2))  # s* = s0 exactly


def test_guards_keep_the_formula_finite_at_zero_or_negative_spacing():
    policy = IDMPolicy(torch.tensor([TRUE]), min_spacing=0.1, max_deceleration=9.0)
    acc, _ = policy.act(states((10.0, -2.0, 0.0), (10.0, -2.0, -3.0), (5.0, 0.0, 1e-9)), None)
    assert torch.isfinite(acc).all()
    assert torch.equal(acc, torch.full_like(acc, -9.0))  # clamped spacing 0.1 m: maximal braking
    mild = IDMPolicy(torch.tensor([TRUE]), max_deceleration=1e4).act(states((1.0, 0.0, 0.05)), None)[0]
    assert float(mild) == pytest.approx(idm_by_hand(1.0, 0.0, 0.1, *TRUE))  # S below 0.1 reads as 0.1


def test_parameter_sets_are_independent_models():
    params = torch.tensor([TRUE, (30.0, 1.0, 2.0, 1.0, 4.0, 1.0), (10.0, 2.5, 0.8, 3.0, 2.0, 4.0)])
    s = torch.tensor([[12.0, -1.0, 20.0], [8.0, 0.5, 15.0]], dtype=torch.float64)
    acc, _ = IDMPolicy(params).act(s.expand(3, 2, 3).unsqueeze(2), None)
    for m in range(3):
        alone, _ = IDMPolicy(params[m:m + 1]).act(s.unsqueeze(0).unsqueeze(2), None)
        torch.testing.assert_close(acc[m], alone[0])
        assert float(acc[m, 0]) == pytest.approx(idm_by_hand(12.0, -1.0, 20.0, *params[m].tolist()))


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match=r"\(M, 6\)"):
        IDMPolicy(torch.ones(2, 5))
    with pytest.raises(ValueError, match="positive"):
        IDMPolicy(torch.tensor([[20.0, -1.0, 1.0, 1.0, 4.0, 2.0]]))


def known_idm_periods(params=TRUE, n_periods=8, seed=0, driver="syn"):
    """Calibration periods whose follower IS an IDM with ``params``, simulated by the package."""
    rng = np.random.default_rng(seed)
    leaders = [leader_profile(rng) for _ in range(n_periods)]
    v0 = [lv[0] * rng.uniform(0.8, 1.1) for lv in leaders]
    s0 = [2.5 + 1.4 * v + rng.uniform(-2, 6) for v in v0]
    stubs = [Period(driver, f"p{i}", "calibration", lv, np.full(len(lv), v), np.full(len(lv), s))
             for i, (lv, v, s) in enumerate(zip(leaders, v0, s0))]
    roll = simulate(IDMPolicy(torch.tensor([params])), PeriodBatch.from_periods(stubs, dtype=torch.float64))
    assert not roll.collided.any()
    return [replace(p, v_follower=roll.speed[0, i].numpy().copy(), spacing=roll.spacing[0, i].numpy().copy())
            for i, p in enumerate(stubs)]


SMALL_GA = {"population": 300, "max_generations": 60, "stall_generations": 20, "runs": 1}


def test_ga_recovers_a_known_idm_driver():
    periods = known_idm_periods()
    best, runs = calibrate(periods, IDMConfig(**SMALL_GA), seed=0)
    assert len(runs) == 1 and best.collisions == 0
    assert best.spacing_rmspe < 0.01
    got = dict(zip(PARAM_NAMES, best.params))
    # v0 (the leader reaches 26 m/s), T and s0 are well identified; beta and b_comf much less so.
    for name, rel in (("v0", 0.05), ("T", 0.1), ("s0", 0.25), ("a_max", 0.25), ("b_comf", 0.5), ("beta", 0.5)):
        true = TRUE[PARAM_NAMES.index(name)]
        assert abs(got[name] - true) <= rel * true, f"{name}: got {got[name]:.3f}, true {true}"
    # The objective is the package's pooled Eq. 5 on those periods, re-scored independently here.
    roll = simulate(IDMPolicy(torch.as_tensor(best.params[None])), PeriodBatch.from_periods(periods, dtype=torch.float64))
    num = sum(((roll.spacing[0, i].numpy() - p.spacing) ** 2).sum() for i, p in enumerate(periods))
    den = sum((p.spacing ** 2).sum() for p in periods)
    assert math.sqrt(num / den) == pytest.approx(best.spacing_rmspe, rel=1e-3)


def test_collision_is_penalised_per_colliding_period():
    n = 50
    crash = Period("c", "crash", "calibration", np.zeros(n), np.full(n, 15.0), np.full(n, 1.0))  # 12.5 m to stop
    calm = known_idm_periods(n_periods=1)[0]
    cfg = IDMConfig(collision_penalty=1.0)
    fitness, rmspe, coll = SpacingObjective([crash, calm], cfg)(np.array([TRUE, TRUE]))
    assert coll.tolist() == [1, 1]
    np.testing.assert_allclose(fitness, rmspe + 1.0)
    fitness0, _, coll0 = SpacingObjective([calm], cfg)(np.array([TRUE]))
    assert coll0.tolist() == [0] and fitness0[0] < 1e-3


def test_runs_are_reproducible_and_independent_of_lockstep():
    periods = known_idm_periods(n_periods=3)
    cfg = IDMConfig(population=40, max_generations=8, stall_generations=5, runs=2, lockstep=1)
    _, a = calibrate(periods, cfg, seed=7)
    _, b = calibrate(periods, cfg, seed=7)
    _, c = calibrate(periods, replace(cfg, lockstep=2), seed=7)
    _, d = calibrate(periods, cfg, seed=8)
    for x, y, z in zip(a, b, c):
        assert np.array_equal(x.params, y.params) and np.array_equal(x.params, z.params)
        assert x.history == z.history
    assert [r.seed for r in a] == [7, 8] and np.array_equal(a[1].params, d[0].params)  # run r uses seed + r
    assert not np.array_equal(a[0].params, d[0].params)


def test_bad_config_is_a_clear_error():
    periods = known_idm_periods(n_periods=1)
    with pytest.raises(ValueError, match="bounds"):
        calibrate(periods, IDMConfig(lower=[1.0, 0.1]), seed=0)
    with pytest.raises(ValueError, match="lower < upper"):
        calibrate(periods, IDMConfig(lower=[50.0, 0.1, 0.1, 0.1, 1.0, 0.1]), seed=0)
    with pytest.raises(ValueError, match="population"):
        calibrate(periods, IDMConfig(population=1), seed=0)


def test_fit_saves_checkpoints_that_load_as_policies(tmp_path):
    data = Dataset(known_idm_periods(n_periods=2, driver="a") + known_idm_periods(n_periods=2, seed=1, driver="b"))
    cfg = IDMConfig(population=30, max_generations=4, stall_generations=4, runs=2)
    task = FitTask(model=cfg, data=data, drivers=["a", "b"], seed=3, out_dir=tmp_path, log_dir=tmp_path / "tb",
                   config_yaml="model: idm", progress=False)
    paths = fit_idm(task)
    assert set(paths) == {"a", "b"} and all(p.exists() for p in paths.values())
    payload = torch.load(paths["a"], weights_only=True)
    assert payload["kind"] == "idm" and payload["param_names"] == list(PARAM_NAMES) and len(payload["runs"]) == 2
    policy = load_policy(paths["a"])
    assert isinstance(policy, IDMPolicy) and policy.params.shape == (1, 6)
    # the run kept is the one best on the selection slice (one of the two calibration periods)
    on_slice = payload["selection"]["runs_on_slice"]
    assert payload["selection"]["holdout_periods"] == 1 and len(on_slice["fitness"]) == 2
    np.testing.assert_allclose(policy.params[0].numpy(), payload["runs"][int(np.argmin(on_slice["fitness"]))]["params"])
    assert any((tmp_path / "tb" / "a").iterdir())  # TensorBoard events per driver
    # An existing checkpoint is kept unless forced.
    stamp = paths["a"].stat().st_mtime_ns
    fit_idm(task)
    assert paths["a"].stat().st_mtime_ns == stamp
    fit_idm(replace(task, force=True))
    assert paths["a"].stat().st_mtime_ns != stamp
    assert load_checkpoint(paths["b"])["config_yaml"] == "model: idm"


AGGRESSIVE = (25.0, 0.8, 2.0, 2.5, 4.0, 1.5)
CAUTIOUS = (14.0, 2.2, 0.9, 1.2, 4.0, 4.0)


def test_the_run_kept_is_the_best_on_the_slice_not_on_calibration_fitness_or_validation(tmp_path, monkeypatch):
    """A driver whose fit periods are one IDM, whose selection slice is another and whose
    validation periods a third; the GA scripted to return one run of each law, the run of the
    fit periods' law with the lowest calibration fitness. The slice's law must be kept."""
    import carfollow.models.calibrate_ga as ga

    fit_part = known_idm_periods(TRUE, n_periods=4, seed=0, driver="a")
    held = [replace(p, period="slice") for p in known_idm_periods(AGGRESSIVE, n_periods=1, seed=1, driver="a")]
    val = [replace(p, period=f"v{i}", split="validation")
           for i, p in enumerate(known_idm_periods(CAUTIOUS, n_periods=2, seed=2, driver="a"))]
    scripted = [(TRUE, 0.001), (AGGRESSIVE, 0.2), (CAUTIOUS, 0.3)]  # (params, calibration fitness)

    def fake_calibrate(periods, cfg, seed, progress=False, desc="", device="cpu"):
        assert [p.period for p in periods] == ["p0", "p1", "p2", "p3"]  # the GA sees the fit part only
        runs = [ga.RunResult(seed + r, np.array(params), f, f, 0, 1, [f], [f]) for r, (params, f) in enumerate(scripted)]
        return min(runs, key=lambda r: r.fitness), runs

    monkeypatch.setattr(ga, "calibrate", fake_calibrate)
    task = FitTask(model=IDMConfig(runs=3), data=Dataset(fit_part + held + val), drivers=["a"], seed=0,
                   out_dir=tmp_path, log_dir=tmp_path / "tb", progress=False, selection_holdout=0.2)
    payload = load_checkpoint(fit_idm(task)["a"])
    on_slice = payload["selection"]["runs_on_slice"]["fitness"]
    val_fitness = SpacingObjective(val, task.model)(np.array([p for p, _ in scripted]))[0]
    # the case disagrees: calibration fitness prefers run 0, the slice run 1, validation run 2
    assert (int(np.argmin([f for _, f in scripted])), int(np.argmin(on_slice)), int(np.argmin(val_fitness))) == (0, 1, 2)
    np.testing.assert_array_equal(payload["state"]["params"][0].numpy(), AGGRESSIVE)
    assert payload["fitness"] == 0.2


@pytest.mark.parametrize("models_innermost", [False, True])
def test_preallocated_rollout_equals_autograd_rollout(models_innermost):
    """The simulator's fast no-grad path (used by the GA) against its autograd path, bit for bit,
    with padding, per-model periods, reaction-time windows, collisions and a NaN, in both storage
    orders of the fast path."""
    rng = np.random.default_rng(1)
    periods = []
    for i in range(6):
        n = int(rng.integers(20, 90))
        vl = np.clip(10 + np.cumsum(rng.normal(0, 0.3, n)), 0, None)
        periods.append(Period("d", f"p{i}", "calibration", vl, vl + rng.normal(0, 1, n), 3 + rng.uniform(0, 5, n)))

    class Wild:
        def __init__(self, history, M):
            self.history, self.k = history, torch.linspace(-3, 3, M).view(-1, 1)
            self.models_innermost = models_innermost

        def initial_memory(self, batch_shape, like):
            return torch.zeros(batch_shape, dtype=like.dtype)

        def act(self, s, step):
            a = self.k * torch.tanh(s[..., 0, 1] + 0.1 * s[..., -1, 2] - 1) + step
            a[0, 0] = torch.nan if bool((step[0, 0] > 0.2) & (step[0, 0] < 0.25)) else a[0, 0]
            return a, step + 0.01

    for history in (1, 4):
        for batch, M in ((PeriodBatch.from_periods(periods, dtype=torch.float64), 5),
                         (PeriodBatch.stack([periods[:4], periods[4:]], dtype=torch.float64), 2)):
            obs = sim_module.broadcast_batch(batch, M)
            with torch.no_grad():
                slow = sim_module._simulate_autograd(Wild(history, M), obs, 0.1)
            fast = simulate(Wild(history, M), batch, n_models=M)
            assert slow.collided.any() and torch.isnan(slow.spacing).any()
            for f in ("speed", "rel_speed", "spacing", "acceleration", "collided", "collision_step"):
                torch.testing.assert_close(getattr(fast, f), getattr(slow, f), rtol=0, atol=0, equal_nan=True,
                                           msg=f)


def test_length_groups_cover_every_period_once_and_do_not_change_the_fitness():
    lengths = [300, 120, 290, 150, 40, 45, 310]
    for overhead in (0.0, 3.0, 1e9):
        groups = length_buckets(lengths, overhead)
        assert sorted(i for g in groups for i in g) == list(range(len(lengths)))
        assert all(min(lengths[i] for i in a) >= max(lengths[i] for i in b) for a, b in itertools.pairwise(groups))
    assert len(length_buckets(lengths, 1e9)) == 1 and len(length_buckets(lengths, 0.0)) == len(set(lengths))
    periods = known_idm_periods(n_periods=5)
    periods = [replace(p, v_leader=p.v_leader[:n], v_follower=p.v_follower[:n], spacing=p.spacing[:n])
               for p, n in zip(periods, (300, 80, 250, 120, 60))]
    X = np.array([TRUE, (30.0, 1.0, 2.0, 1.0, 4.0, 1.0), (10.0, 2.5, 0.8, 3.0, 2.0, 4.0)])
    grouped = SpacingObjective(periods, IDMConfig(bucket_overhead=0.0, step_elements=2))
    single = SpacingObjective(periods, IDMConfig(bucket_overhead=-1.0))
    assert len(grouped.buckets) == 5 and len(single.buckets) == 1
    for a, b in zip(grouped(X), single(X)):
        np.testing.assert_allclose(a, b, rtol=1e-5)
    # and both equal the package's metrics on one rollout of all periods, up to the t = 0
    # observations the GA's denominator keeps (its fitness unchanged since the metric left them out)
    roll = simulate(IDMPolicy(torch.as_tensor(X, dtype=torch.float32)), PeriodBatch.from_periods(periods), n_models=3)
    first = sum(float(p.spacing[0]) ** 2 for p in periods)
    scale = np.sqrt(single.observed / (single.observed - first))
    np.testing.assert_allclose(single(X)[1] * scale, evaluate(roll)["spacing_rmspe"].numpy(), rtol=1e-5)


def test_stall_rule_is_matlabs_weighted_relative_change():
    # MATLAB: (1/W) sum_i 0.5^(W-i) |f_i - f_{i-1}| / (|f_{i-1}| + 1) <= tol, once Gen > W.
    flat = [0.5] * 10 + [0.2] * 5
    assert not stalled(flat[:5], window=5, tolerance=1e-6)  # needs more than `window` generations
    assert not stalled(flat[:11], window=5, tolerance=1e-6)  # the drop from 0.5 was the last change
    # four generations later the drop weighs 0.5^4: 0.3 / 1.5 / 16 / 5 = 2.5e-3
    assert not stalled(flat, window=5, tolerance=1e-3) and stalled(flat, window=5, tolerance=3e-3)
    assert stalled([0.5] * 10 + [0.2] * 40, window=5, tolerance=1e-6)  # flat for longer than the window
    creeping = [0.2 * (1 - 1e-5) ** g for g in range(50)]  # improving by 2e-6 (absolute) a generation
    change = sum(0.5 ** (20 - i) * 2e-6 / 1.2 for i in range(1, 21)) / 20  # about 1.7e-7
    assert stalled(creeping, window=20, tolerance=2 * change) and not stalled(creeping, window=20, tolerance=change / 2)
