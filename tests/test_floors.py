"""The reference rows: the generator's driver law as a simulator policy (oracle, memoryless
oracle) and zero acceleration (carfollow/experiments/floors.py, data_synth/policy.py)."""

import numpy as np
import pytest
import torch

from carfollow.data import load_dataset
from carfollow.data.dataset import PeriodBatch
from carfollow.experiments.floors import floors_stage
from carfollow.sim.scoring import score_stacked
from carfollow.sim.simulator import simulate
from data_synth import GeneratorConfig, write
from data_synth.policy import DriverLawPolicy, read_drivers


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    out = tmp_path_factory.mktemp("floors") / "synth"
    write(GeneratorConfig(drivers=3, periods=10, calibration=6, seed=1, trip_seconds=600), out, progress=False)
    return load_dataset(out / "dataset.parquet")


def test_true_parameters_are_read_back_from_drivers_csv(synth):
    import pandas as pd

    params = read_drivers(synth.source)
    frame = pd.read_csv(f"{synth.source.rsplit('/', 1)[0]}/drivers.csv", dtype={"driver": str})
    assert sorted(params) == synth.drivers == sorted(frame["driver"])
    for _, row in frame.iterrows():
        p = params[row["driver"]]
        assert p.style == row["style"] and p.tau_r == pytest.approx(row["tau_r"]) and p.V0 == pytest.approx(row["V0"])


def test_driver_law_policy_rows_are_independent_drivers(synth):
    """Without noise, driver d's row of a stacked rollout is that driver's law alone (the
    adapter maps model rows to parameter sets), and the delay changes the trajectory."""
    params = read_drivers(synth.source)
    laws = [params[d] for d in synth.drivers]
    val = [synth.select(d, split="validation").periods for d in synth.drivers]
    stacked = simulate(DriverLawPolicy(laws, noise=False), PeriodBatch.stack(val, dtype=torch.float64), n_models=3)
    for m, (law, periods) in enumerate(zip(laws, val)):
        alone = simulate(DriverLawPolicy([law], noise=False), PeriodBatch.from_periods(periods, dtype=torch.float64))
        T = alone.spacing.shape[-1]
        torch.testing.assert_close(stacked.spacing[m, :len(periods), :T] * alone.mask[0],
                                   alone.spacing[0] * alone.mask[0])
    quick = simulate(DriverLawPolicy(laws[:1], noise=False, reaction_delay=False),
                     PeriodBatch.from_periods(val[0], dtype=torch.float64))
    assert not torch.allclose(quick.spacing[0], stacked.spacing[0, :len(val[0]), :quick.spacing.shape[-1]])
    # a seed reproduces a noisy rollout; another seed draws other noise
    noisy = [simulate(DriverLawPolicy(laws[:1], seed=s), PeriodBatch.from_periods(val[0])).spacing for s in (4, 4, 5)]
    assert torch.equal(noisy[0], noisy[1]) and not torch.equal(noisy[0], noisy[2])


def test_oracle_beats_the_memoryless_oracle_and_zero_acceleration(synth):
    """Measured (docs/deviations.md): the true law ~0.07-0.08 validation spacing RMSPE on the quick data,
    the delay-free law ~0.11, zero acceleration > 1. Over 3 noise seeds, on this tiny dataset too."""
    params = read_drivers(synth.source)
    laws = [params[d] for d in synth.drivers]
    val = [synth.select(d, split="validation").periods for d in synth.drivers]

    def score(**kw):
        return np.mean([np.mean([s["spacing_rmspe"] for s in score_stacked(DriverLawPolicy(laws, seed, **kw), val)])
                        for seed in range(3)])

    oracle, memoryless = score(), score(reaction_delay=False)
    rows = floors_stage(synth, seed=0)
    zero = rows["zero_acceleration"]["intra_mean"]["spacing_rmspe"]["mean"]
    assert oracle < memoryless < zero, (oracle, memoryless, zero)
    assert set(rows) == {"zero_acceleration", "oracle", "memoryless_oracle"}
    for row in rows.values():
        assert set(row["intra"]) == set(synth.drivers)
        inter = np.asarray(row["inter"]["spacing_rmspe"])
        assert inter.shape == (3, 3) and np.isfinite(inter).all()
    # the oracle row is the seed-0 rollout scored above; zero acceleration is the same on every row
    seed0 = score_stacked(DriverLawPolicy(laws, 0), val)
    assert [rows["oracle"]["intra"][d]["spacing_rmspe"] for d in synth.drivers] == \
        pytest.approx([s["spacing_rmspe"] for s in seed0])
    zero_inter = np.asarray(rows["zero_acceleration"]["inter"]["spacing_rmspe"])
    assert (zero_inter == zero_inter[0]).all()


def test_real_data_get_only_the_zero_row(tmp_path):
    from carfollow.data import Dataset

    from .test_data import consistent_period

    ds = Dataset([consistent_period("a", "p0"), consistent_period("a", "p1", split="validation", seed=1)])
    path = ds.save(tmp_path / "real.parquet")
    rows = floors_stage(load_dataset(path))
    assert set(rows) == {"zero_acceleration"}
    assert set(rows["zero_acceleration"]["per_period"]) == {"p1"}  # one driver: per-period values for the paired test
    assert rows["zero_acceleration"]["per_period"]["p1"] == pytest.approx(rows["zero_acceleration"]["intra"]["a"]["spacing_rmspe"])
