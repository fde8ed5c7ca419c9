"""Bootstrap intervals, paired Wilcoxon tests and Holm's correction (carfollow/report/uncertainty.py)."""

import numpy as np
import pytest
from scipy import stats

from carfollow.report import uncertainty as U


def test_mean_ci_is_scipys_bca_bootstrap_over_drivers_seeded():
    x = np.array([0.11, 0.15, 0.09, 0.2, 0.13, 0.12, 0.3, 0.1])
    got = U.mean_ci(x, seed=3)
    ref = stats.bootstrap((x,), np.mean, confidence_level=0.95, n_resamples=U.N_RESAMPLES, method="BCa",
                          rng=np.random.default_rng(3)).confidence_interval
    assert got["method"] == "BCa" and got["n"] == 8 and got["undefined"] == 0
    assert got["mean"] == pytest.approx(x.mean())
    assert (got["low"], got["high"]) == (pytest.approx(ref.low), pytest.approx(ref.high))
    assert got["low"] < x.mean() < got["high"]
    assert U.mean_ci(x, seed=3) == got  # the seed reproduces it
    assert U.mean_ci(x, seed=4)["low"] != got["low"]


def test_mean_ci_counts_and_drops_undefined_values_and_handles_small_samples():
    got = U.mean_ci([0.1, np.nan, 0.3, 0.2], seed=0)
    assert got["n"] == 3 and got["undefined"] == 1 and got["mean"] == pytest.approx(0.2)
    one = U.mean_ci([0.4, np.nan])
    assert one["mean"] == pytest.approx(0.4) and np.isnan(one["low"]) and np.isnan(one["high"])
    same = U.mean_ci([0.2, 0.2, 0.2])
    assert (same["low"], same["high"], same["method"]) == (0.2, 0.2, "degenerate")


def test_per_unit_mean_averages_seeds_within_a_driver():
    got = U.per_unit_mean({"D1": [0.1, 0.3], "D2": [0.2, np.nan], "D3": [np.nan]})
    assert got["D1"] == pytest.approx(0.2) and got["D2"] == pytest.approx(0.2) and np.isnan(got["D3"])


def test_holm_matches_a_hand_computed_case():
    # sorted p: 0.01 (x4 = 0.04), 0.02 (x3 = 0.06), 0.03 (x2 = 0.06 after the running max), 0.5 (x1)
    got = U.holm([0.03, 0.5, 0.01, 0.02])
    np.testing.assert_allclose(got, [0.06, 0.5, 0.04, 0.06])
    # capped at 1, running maximum keeps the order, NaN is neither counted nor changed
    got = U.holm([0.4, np.nan, 0.45])
    assert got[0] == pytest.approx(0.8) and np.isnan(got[1]) and got[2] == pytest.approx(0.8)
    assert U.holm([0.9, 0.6])[0] == 1.0


def test_verdict_logic():
    assert U.verdict(0.01, -5.0) == "better"
    assert U.verdict(0.01, 5.0) == "worse"
    assert U.verdict(0.05, -5.0) == "not distinguishable"  # 5 % is not below 5 %
    assert U.verdict(float("nan"), -5.0) == "not distinguishable"
    assert U.verdict(0.001, 0.0) == "not distinguishable"


def test_paired_test_is_scipys_wilcoxon_and_drops_zero_differences():
    rng = np.random.default_rng(0)
    drivers = [f"D{i}" for i in range(12)]
    other = {d: 0.12 + 0.02 * rng.random() for d in drivers}
    ref = {d: v - 0.01 - 0.005 * rng.random() for d, v in other.items()}  # always lower
    ref["D0"] = other["D0"]  # one tie: a zero difference, dropped
    other["D11"] = np.nan   # undefined: not a pair
    got = U.paired_test(ref, other)
    a = np.array([ref[d] for d in drivers[:11]])
    b = np.array([other[d] for d in drivers[:11]])
    res = stats.wilcoxon(a, b, zero_method="wilcox")
    assert got["n"] == 11 and got["nonzero"] == 10
    assert got["statistic"] == pytest.approx(res.statistic) and got["p"] == pytest.approx(res.pvalue)
    # 10 non-zero differences, all negative: exact two-sided p = 2 / 2^10
    assert got["p"] == pytest.approx(2 / 2 ** 10)
    assert got["signed_rank_sum"] == pytest.approx(-55.0)
    assert got["median_difference"] < 0


@pytest.mark.parametrize("p, adjusted", [
    # sorted 0.005, 0.01, 0.03, 0.04 -> 4 x 0.005, 3 x 0.01, 2 x 0.03, max(0.06, 1 x 0.04); input order
    ([0.01, 0.04, 0.03, 0.005], [0.03, 0.06, 0.06, 0.02]),
    # NaN is left out of the family (m = 3) and stays NaN
    ([0.2, np.nan, 0.3, 0.01], [0.4, np.nan, 0.4, 0.03]),
    # capped at 1; the running maximum keeps a larger p's adjusted value at least the smaller's
    ([0.5, 0.6], [1.0, 1.0]),
    ([0.02, 0.02, 0.5], [0.06, 0.06, 0.5]),
])
def test_holm_adjusts_by_its_step_down_definition(p, adjusted):
    np.testing.assert_allclose(U.holm(p), adjusted, rtol=1e-12)


def test_identical_models_are_not_distinguishable_and_the_table_is_holm_corrected():
    drivers = [f"D{i}" for i in range(10)]
    base = {d: 0.1 + 0.01 * i for i, d in enumerate(drivers)}
    per_unit = {
        "ddpg_vrt": base,
        "same": dict(base),                                    # every difference zero: p = 1
        "worse_model": {d: v + 0.02 + 0.001 * i for i, (d, v) in enumerate(base.items())},
        "better_model": {d: v - 0.03 for d, v in base.items()},
        "noise": {d: v + (0.001 if i % 2 else -0.001) * (i + 1) for i, (d, v) in enumerate(base.items())},
    }
    rows = {r["model"]: r for r in U.paired_comparisons(per_unit, "ddpg_vrt")}
    assert set(rows) == {"same", "worse_model", "better_model", "noise"}
    assert rows["same"]["p"] == 1.0 and rows["same"]["verdict"] == "not distinguishable"
    assert rows["worse_model"]["verdict"] == "better"   # DDPGvRT is lower than it
    assert rows["better_model"]["verdict"] == "worse"
    assert rows["noise"]["verdict"] == "not distinguishable"
    # exact two-sided p of 10 differences of one sign: 2 / 2^10; Holm over the family of 4 by hand:
    # sorted p 2/1024, 2/1024, 0.846, 1 times 4, 3, 2, 1, running maximum, capped at 1
    assert rows["worse_model"]["p"] == rows["better_model"]["p"] == pytest.approx(2 / 2**10)
    assert {m: rows[m]["p_holm"] for m in rows} == pytest.approx(
        {"same": 1.0, "worse_model": 4 * 2 / 2**10, "better_model": 4 * 2 / 2**10, "noise": 1.0})
    assert U.paired_comparisons(per_unit, "absent") == []
