"""The comparison stage: per-driver values over seeds, intervals, paired tests, and the pooled
(one-driver) case paired over validation periods (carfollow/analysis/comparison.py)."""

import numpy as np
import pytest
import torch

from carfollow.analysis import uncertainty as U
from carfollow.analysis.comparison import comparison_stage, per_seed
from carfollow.data import Dataset
from carfollow.models.checkpoint import save_checkpoint
from carfollow.pipeline.floors import floors_stage
from carfollow.report.writer import conclusions, headline_md, paired_md

from .helpers import consistent_period

DRIVERS = [f"D{i}" for i in range(8)]


def _intra(values):
    return {d: {"spacing_rmspe": v, "speed_rmspe": v / 3, "collisions": 0, "periods": 3} for d, v in zip(DRIVERS, values)}


def _model(seeds_values):
    first = seeds_values[0]
    return {"kind": "x", "fit_seconds": 1.0, "intra": _intra(first), "checkpoints": {}, "collisions":
            {"validation": 0, "validation_periods": 24},
            "intra_mean": {k: {"mean": float(np.mean(first)) / (3 if k == "speed_rmspe" else 1), "std": 0.0}
                           for k in ("spacing_rmspe", "speed_rmspe")},
            "per_seed": {str(s): {"intra": _intra(v), "checkpoints": {}} for s, v in enumerate(seeds_values)}}


def test_seeds_are_averaged_per_driver_before_the_bootstrap_and_the_test():
    rng = np.random.default_rng(0)
    base = 0.1 + 0.05 * rng.random(8)
    models = {"ddpg_vrt": _model([base, base + 0.02]),               # driver mean: base + 0.01
              "idm": _model([base + 0.05, base + 0.03]),              # driver mean: base + 0.04, always higher
              # driver mean: DDPGvRT's -/+ 0.001 ... 0.008, signs alternating: signed-rank sum 4
              "rnn": _model([base + 0.01 + 0.001 * (-1) ** np.arange(8) * np.arange(1, 9)] * 2)}
    ds = Dataset([consistent_period(d, f"{d}-v", split="validation", seed=i) for i, d in enumerate(DRIVERS)])
    out = comparison_stage(ds, models, None, seed=0)
    assert out["seeds"] == ["0", "1"] and out["unit"] == "driver"
    np.testing.assert_allclose(list(out["per_unit"]["ddpg_vrt"]["intra_spacing_rmspe"].values()), base + 0.01)
    assert out["per_seed_unit"]["idm"]["intra_spacing_rmspe"]["D3"] == pytest.approx([base[3] + 0.05, base[3] + 0.03])
    ci = out["ci"]["ddpg_vrt"]["intra_spacing_rmspe"]
    assert ci == U.mean_ci(list(out["per_unit"]["ddpg_vrt"]["intra_spacing_rmspe"].values()), seed=0)
    assert ci["mean"] == pytest.approx(np.mean(base) + 0.01) and ci["low"] < ci["mean"] < ci["high"]
    # every pair of models, Holm over the whole family of 3 pairs
    assert [(r["a"], r["b"]) for r in out["paired"]] == [("ddpg_vrt", "idm"), ("ddpg_vrt", "rnn"), ("idm", "rnn")]
    rows = {r["b"]: r for r in out["paired"] if r["a"] == "ddpg_vrt"}
    assert rows["idm"]["median_difference"] == pytest.approx(-0.03)
    assert rows["idm"]["mean_difference"] == pytest.approx(-0.03)
    assert rows["idm"]["p"] == pytest.approx(2 / 2 ** 8)  # every driver lower: exact two-sided p
    assert rows["idm"]["p_holm"] == pytest.approx(3 * 2 / 2 ** 8) and rows["idm"]["verdict"] == "better"
    assert rows["rnn"]["verdict"] == "not distinguishable" and rows["rnn"]["signed_rank_sum"] == pytest.approx(4.0)
    assert rows["rnn"]["statistic"] == pytest.approx(16.0)  # min(R+, R-) = min(20, 16)
    lines = conclusions({"models": models, "comparison": out})
    assert lines[0].startswith("**Partly supported**") and "lower than that of IDM" in lines[0]
    assert "comparable to that of RNN" in lines[0]
    results = {"models": models, "comparison": out, "floors": {}}
    assert "| DDPGvRT vs IDM | 8 (8) | -0.0300 | -0.0300 |" in paired_md(results)
    assert f"{ci['mean']:.3f} [{ci['low']:.3f}, {ci['high']:.3f}]" in headline_md(results)


def test_a_run_without_per_seed_is_its_one_seed():
    res = {"intra": {"a": {"spacing_rmspe": 0.1}}, "checkpoints": {"a": "x.pt"}, "inter": None}
    assert per_seed(res) == {"0": {"intra": res["intra"], "checkpoints": res["checkpoints"], "inter": None}}


def test_one_pooled_driver_is_paired_over_validation_periods(tmp_path):
    periods = [consistent_period("pooled", f"p{i}", split="validation" if i >= 2 else "calibration", seed=i)
               for i in range(9)]
    ds = Dataset(periods)
    idm = {"params": torch.tensor([18.0, 1.4, 1.3, 1.8, 4.0, 2.5]), "min_spacing": 0.1, "max_deceleration": 9.0}
    paths = {"ddpg_vrt": save_checkpoint(tmp_path / "a.pt", "idm", idm),
             "zero": save_checkpoint(tmp_path / "z.pt", "zero", {})}
    models = {m: {"intra": {"pooled": {"spacing_rmspe": 0.1, "speed_rmspe": 0.1}}, "checkpoints": {"pooled": str(p)}}
              for m, p in paths.items()}
    floors = floors_stage(ds)
    out = comparison_stage(ds, models, floors, seed=0)
    assert out["unit"] == "period" and out["paired_metric"] == "period_spacing_rmspe"
    per = out["per_unit"]
    assert set(per["ddpg_vrt"]["period_spacing_rmspe"]) == {f"p{i}" for i in range(2, 9)}
    # the zero model's per-period values are the zero floor's (same policy, same periods)
    assert per["zero"]["period_spacing_rmspe"] == pytest.approx(floors["zero_acceleration"]["per_period"])
    [pair] = out["paired"]
    assert (pair["a"], pair["b"], pair["n"]) == ("ddpg_vrt", "zero", 7) and np.isfinite(pair["p"])
    refs = {(r["a"], r["b"]): r for r in out["paired_references"]}
    assert set(refs) == {("ddpg_vrt", "zero_acceleration"), ("zero", "zero_acceleration")}
    assert refs[("ddpg_vrt", "zero_acceleration")]["statistic"] == pair["statistic"]
    assert np.isnan(refs[("ddpg_vrt", "zero_acceleration")]["p_holm"])  # outside the family
    assert out["ci"]["ddpg_vrt"]["period_spacing_rmspe"]["n"] == 7
    # the headline's pooled values (0.1 each here) do not separate them: no disagreement flagged
    assert pair["headline_difference"] == 0 and not pair["direction_differs"]


def test_a_pair_whose_pooled_value_and_per_period_test_disagree_says_so(tmp_path):
    # Found on NGSIM: DDPGvRT's pooled RMSPE below RNN's while the per-period test called it worse.
    periods = [consistent_period("pooled", f"p{i}", split="validation" if i >= 2 else "calibration", seed=i)
               for i in range(9)]
    ds = Dataset(periods)
    # an IDM that is further off than zero acceleration on 6 of the 7 validation periods
    idm = {"params": torch.tensor([30.0, 1.0, 2.0, 1.0, 4.0, 2.0]), "min_spacing": 0.1, "max_deceleration": 9.0}
    paths = {"idm": save_checkpoint(tmp_path / "a.pt", "idm", idm), "zero": save_checkpoint(tmp_path / "z.pt", "zero", {})}
    pooled = {"idm": 0.05, "zero": 0.1}  # as if the pooled RMSPE (long periods weigh more) ranked them the other way
    models = {m: {"intra": {"pooled": {"spacing_rmspe": pooled[m], "speed_rmspe": 0.1}}, "checkpoints": {"pooled": str(p)}}
              for m, p in paths.items()}
    out = comparison_stage(ds, models, {}, seed=0)
    [pair] = out["paired"]
    assert pair["signed_rank_sum"] > 0  # IDM higher per period
    assert pair["headline_difference"] == pytest.approx(-0.05) and pair["direction_differs"]
    row = next(line for line in paired_md({"models": models, "comparison": out, "floors": {}}).splitlines()
               if line.startswith("| IDM vs Zero acc."))
    assert "The pooled value and the per-period test point opposite ways" in row and "(IDM lower)" in row


def test_summaries_leave_undefined_values_out():
    from carfollow.pipeline.validation import inter_summary, intra_summary

    per_driver = {"a": {"validation": {"speed_rmspe": 0.1}}, "b": {"validation": {"speed_rmspe": float("nan")}},
                  "c": {"validation": {"speed_rmspe": 0.3}}}
    assert intra_summary(per_driver, "speed_rmspe") == (pytest.approx(0.2), pytest.approx(0.1))
    m = np.array([[0.0, 0.2, np.nan], [0.4, 0.0, 0.6], [0.8, 1.0, 0.0]])
    assert inter_summary(m)[0] == pytest.approx(0.6)


def test_the_report_says_when_no_pair_can_be_separated_after_holm():
    # 6 drivers, every difference of one sign: p = 2/64 each, Holm over 8 rows gives 0.25
    rows = [{"a": "ddpg_vrt", "b": f"m{i}", "n": 6, "nonzero": 6, "median_difference": -0.01, "statistic": 0.0,
             "p": 2 / 64, "p_holm": min(1.0, 8 * 2 / 64), "verdict": "not distinguishable"} for i in range(8)]
    results = {"models": {"ddpg_vrt": {}, **{r["b"]: {} for r in rows}},
               "comparison": {"unit": "driver", "paired": rows}, "floors": {}}
    text = paired_md(results)
    assert "No model pair can be separated at 5 % by this design" in text
    assert "adjusted p 0.250" in text and "at least 9 drivers" in text
    results["models"]["ddpg_vrt"] = {"intra_mean": {k: {"mean": 0.2} for k in ("spacing_rmspe", "speed_rmspe")}}
    results["comparison"]["ci"] = {"ddpg_vrt": {"intra_spacing_rmspe": {"mean": 0.3}, "intra_speed_rmspe": {"mean": 0.07}}}
    lines = conclusions(results)
    assert lines[0].startswith("**Not testable at this size**") and "6 drivers" in lines[0]
    assert "this run's means are 30.0 % and 7.0 %" in lines[-1]  # the headline's seed-averaged means
    # 9 drivers can: 8 x 2/512 = 0.031; no note then
    for r in rows:
        r.update(n=9, nonzero=9, p=2 / 512)
    assert "No model pair can be separated" not in paired_md(results)
    assert not conclusions(results)[0].startswith("**Not testable")


def test_the_headline_of_a_pooled_driver_with_seeds_shows_every_seed_not_the_first():
    # Found on the NGSIM I-80 run: the pooled cell and the collision count were seed 0's alone
    # (a failed seed 0 made DDPGs read 4.441 and 20/20 while seeds 1, 2 scored 0.400 and 0.439).
    def seed(v, coll):
        return {"intra": {"pooled": {"spacing_rmspe": v, "speed_rmspe": v / 4, "collisions": coll, "periods": 20}},
                "checkpoints": {}}

    model = {"kind": "ddpg", "fit_seconds": 9.0, "intra": seed(4.441, 20)["intra"], "checkpoints": {},
             "collisions": {"validation": 20, "validation_periods": 20},
             "intra_mean": {"spacing_rmspe": {"mean": 4.441}, "speed_rmspe": {"mean": 1.11}},
             "per_seed": {"0": seed(4.441, 20), "1": seed(0.400, 0), "2": seed(0.439, 1)}}
    comp = {"unit": "period", "seeds": ["0", "1", "2"],
            "ci": {"ddpg_s": {"period_spacing_rmspe": {"mean": 1.8, "low": 1.6, "high": 2.5, "n": 20}}}}
    row = next(line for line in headline_md({"models": {"ddpg_s": model}, "comparison": comp}).splitlines()
               if line.startswith("| DDPGs"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == f"{np.mean([4.441, 0.400, 0.439]):.3f} [0.400, 4.441]; per period 1.800 [1.600, 2.500]"
    assert cells[2] == f"{np.mean([4.441, 0.400, 0.439]) / 4:.3f} [0.100, 1.110]"
    assert cells[5] == "21/60"
    # one seed: its value alone, its own count
    one = {**model, "per_seed": {"0": seed(4.441, 20)}}
    row = next(line for line in headline_md({"models": {"ddpg_s": one}, "comparison": {**comp, "seeds": ["0"]}})
               .splitlines() if line.startswith("| DDPGs"))
    assert "| 4.441; per period" in row and "| 20/20 |" in row
    # a kind without a seed (Loess) holds the first seed's models under every seed: counted once
    same = {"intra": {"pooled": {"spacing_rmspe": 0.5, "speed_rmspe": 0.1, "collisions": 1, "periods": 20}},
            "checkpoints": {"pooled": "loess.pt"}}
    loess = {**model, "per_seed": {s: same for s in ("0", "1", "2")}}
    row = next(line for line in headline_md({"models": {"loess": loess}, "comparison": comp}).splitlines()
               if line.startswith("| Loess"))
    assert "| 0.500 |" in row and "| 1/20 |" in row
