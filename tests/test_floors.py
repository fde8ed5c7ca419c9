"""The reference rows: the generator's driver law as a simulator policy (oracle, memoryless
oracle) and zero acceleration (carfollow/pipeline/floors.py, data_synth/policy.py)."""

import numpy as np
import pytest
import torch

from carfollow.data import load_dataset
from carfollow.data.dataset import PeriodBatch
from carfollow.pipeline.floors import floors_stage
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


def test_reference_rows_noise_off_and_the_mean_of_noise_draws(synth):
    """Every reference row says what it is; a noisy row is the mean of its seeded draws."""
    params = read_drivers(synth.source)
    laws = [params[d] for d in synth.drivers]
    val = [synth.select(d, split="validation").periods for d in synth.drivers]
    rows = floors_stage(synth, seed=2, draws=5)
    assert list(rows) == ["zero_acceleration", "oracle_noise_free", "oracle", "memoryless_oracle_noise_free",
                          "memoryless_oracle"]
    for name, row in rows.items():
        assert row["label"] and row["what"], name  # every reference row says what it is
        assert set(row["intra"]) == set(synth.drivers)
        inter = np.asarray(row["inter"]["spacing_rmspe"])
        assert inter.shape == (3, 3) and np.isfinite(inter).all()

    def mean(name):
        return rows[name]["intra_mean"]["spacing_rmspe"]["mean"]

    zero = mean("zero_acceleration")
    assert mean("oracle_noise_free") < mean("memoryless_oracle_noise_free") < zero
    assert mean("oracle") < mean("memoryless_oracle") < zero
    # the noisy row is the mean over 5 seeded draws (seeds 2..6), each kept, with its spread
    noisy = rows["oracle"]
    assert noisy["seeds"] == [2, 3, 4, 5, 6] and list(noisy["per_draw"]) == ["2", "3", "4", "5", "6"]
    by_seed = [score_stacked(DriverLawPolicy(laws, s), val) for s in range(2, 7)]
    for k, d in enumerate(synth.drivers):
        assert noisy["intra"][d]["spacing_rmspe"] == pytest.approx(np.mean([b[k]["spacing_rmspe"] for b in by_seed]))
        assert noisy["intra"][d]["periods"] == 5 * len(val[k])  # counts summed over the draws
    draws = noisy["intra_mean"]["spacing_rmspe"]["draws"]
    assert draws == pytest.approx([np.mean([s["spacing_rmspe"] for s in b]) for b in by_seed])
    assert len(set(draws)) == 5  # the draws differ: one draw alone is a random score
    quiet = score_stacked(DriverLawPolicy(laws, noise=False), val)
    assert [rows["oracle_noise_free"]["intra"][d]["spacing_rmspe"] for d in synth.drivers] == \
        pytest.approx([s["spacing_rmspe"] for s in quiet])
    zero_inter = np.asarray(rows["zero_acceleration"]["inter"]["spacing_rmspe"])
    assert (zero_inter == zero_inter[0]).all()
    # a run that fits the zero model itself gets no second zero row
    assert "zero_acceleration" not in floors_stage(synth, draws=1, zero=False)
    with pytest.raises(ValueError, match="draws=0"):
        floors_stage(synth, draws=0)


def test_real_data_get_only_the_zero_row(tmp_path):
    from carfollow.data import Dataset

    from .helpers import consistent_period

    ds = Dataset([consistent_period("a", "p0"), consistent_period("a", "p1", split="validation", seed=1)])
    path = ds.save(tmp_path / "real.parquet")
    rows = floors_stage(load_dataset(path))
    assert set(rows) == {"zero_acceleration"}
    assert set(rows["zero_acceleration"]["per_period"]) == {"p1"}  # one driver: per-period values for the paired test
    assert rows["zero_acceleration"]["per_period"]["p1"] == pytest.approx(rows["zero_acceleration"]["intra"]["a"]["spacing_rmspe"])


def test_the_law_with_its_noise_off_scores_below_every_noisy_draw(tmp_path):
    """The report's oracle was one noisy draw of the generator's law, a random score: measured on the
    quick profile's data, the law with its noise off scores 0.087 validation spacing RMSPE, below
    every one of 5 noisy draws (0.089-0.099), and so for the memoryless law (0.113; 0.115-0.129).
    Here on 6 drivers x 6 validation periods (on 3 drivers x 4 periods one draw can come below it:
    a reference, not a bound)."""
    write(GeneratorConfig(drivers=6, periods=12, calibration=6, seed=1, trip_seconds=600), tmp_path, progress=False)
    rows = floors_stage(load_dataset(tmp_path / "dataset.parquet"), seed=0, draws=5)
    for law in ("oracle", "memoryless_oracle"):
        quiet = rows[f"{law}_noise_free"]["intra_mean"]["spacing_rmspe"]["mean"]
        noisy = rows[law]["intra_mean"]["spacing_rmspe"]
        assert quiet < min(noisy["draws"]) <= noisy["mean"], (law, quiet, noisy)
        assert (noisy["low"], noisy["high"]) == (min(noisy["draws"]), max(noisy["draws"]))
