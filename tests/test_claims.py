"""The claims table: each verdict follows from its test, and a report re-renders from results.json."""

import json

import numpy as np
import pytest

from carfollow.analysis import uncertainty as U
from carfollow.errors import UserError
from carfollow.report.__main__ import rerender
from carfollow.report.claims import claims


def _results(per_driver: dict[str, np.ndarray], adapt_first=None, adapt_last=None) -> dict:
    """A results dict as the pipeline writes it, from per-driver intra spacing errors of each model
    (the speed and inter-driver errors a fixed share of them)."""
    drivers = [f"d{i}" for i in range(len(next(iter(per_driver.values()))))]
    unit = {m: dict(zip(drivers, map(float, v))) for m, v in per_driver.items()}
    inter = {m: {d: 1.5 * x for d, x in u.items()} for m, u in unit.items()}
    speed = {m: {d: 0.3 * x for d, x in u.items()} for m, u in unit.items()}
    ci = {m: {"intra_spacing_rmspe": {"mean": float(np.mean(v)), "low": 0.0, "high": 1.0},
              "intra_speed_rmspe": {"mean": 0.3 * float(np.mean(v)), "low": 0.0, "high": 1.0},
              "inter_spacing_rmspe": {"mean": 1.5 * float(np.mean(v)), "low": 0.0, "high": 1.0}}
          for m, v in per_driver.items()}
    iv = [{"model": m, **U.paired_test(unit[m], inter[m])} for m in unit]
    for row, adj in zip(iv, U.holm([r["p"] for r in iv])):
        row["p_holm"], row["verdict"] = float(adj), U.verdict(adj, row["signed_rank_sum"])
    variants = {}
    for rt, base in (("ddpg_srt", "ddpg_s"), ("nna_rt", "nna")):
        if rt in unit and base in unit:
            row = U.paired_test(unit[rt], unit[base])
            variants[f"{rt}_vs_{base}"] = {**row, "verdict": U.verdict(row["p"], row["signed_rank_sum"])}
    adaptivity = None
    if adapt_first is not None:
        adaptivity = {"runs": [{"source": f"s{i}", "target": f"t{i}", "validation_spacing_rmspe": [f, *[last] * 3]}
                               for i, (f, last) in enumerate(zip(adapt_first, adapt_last))]}
    return {"data": {"name": "synthetic"}, "models": {m: {} for m in per_driver}, "adaptivity": adaptivity,
            "comparison": {"unit": "driver", "ci": ci, "paired": U.all_pairs(unit), "paired_speed": U.all_pairs(speed),
                           "per_unit": {m: {"inter_spacing_rmspe": inter[m]} for m in unit},
                           "inter_vs_intra": iv, "variants": variants, "table4": None}}


def _verdicts(results) -> dict[str, str]:
    return {row[0]: row[-1] for row in claims(results)}


MODELS = ("ddpg_s", "ddpg_v", "ddpg_vrt", "ddpg_srt", "idm", "rnn", "nna", "nna_rt", "loess")


def test_verdicts_follow_the_tests():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.3, 14)
    # DDPGvRT lowest on every driver, IDM higher than DDPGvRT but lower than the rest, DDPGsRT below
    # DDPGs on every driver (contradicting the paper), NNaRT equal to NNa up to noise
    noise = rng.normal(0, 0.01, 14)
    per = {"ddpg_vrt": base, "idm": base + 0.05, "rnn": base + 0.1, "nna": base + 0.12, "loess": base + 0.11,
           "ddpg_v": base + 0.2, "ddpg_s": base + 0.4, "ddpg_srt": base + 0.3, "nna_rt": base + 0.12 + noise}
    v = _verdicts(_results(per, adapt_first=[0.5] * 6, adapt_last=[0.3, 0.31, 0.32, 0.33, 0.34, 0.35]))
    assert v["DDPGvRT has the lowest intra-driver spacing error of all models (Fig. 7)"] == "reproduced"
    assert v["DDPGvRT is below the traditional model, IDM"] == "reproduced"
    assert v["Speed reward beats spacing reward: DDPGv below DDPGs (section 6.1)"] == "reproduced"
    assert v["DDPGsRT is less accurate than DDPGs (why Table 3 leaves it out)"] == "contradicted"
    assert v["NNaRT is less accurate than NNa (why Table 3 leaves it out)"] == "not reproduced"
    assert v["Inter-driver errors exceed intra-driver errors, for every model (Fig. 7, section 7)"] == "reproduced"
    assert v["Retraining on a new driver lowers the error on that driver (Fig. 10)"] == "reproduced"
    assert v["DDPGvRT's spacing and speed errors are 18 % and 5 % (abstract)"] == "not comparable"
    assert v["Models generalise better to drivers of the calibration driver's own style (Table 4)"] == "not run"


def test_one_model_ahead_contradicts_lowest():
    base = np.linspace(0.2, 0.3, 14)
    per = {"ddpg_vrt": base, "idm": base - 0.05, "rnn": base + 0.1}
    rows = {row[0]: row for row in claims(_results(per))}
    lowest = rows["DDPGvRT has the lowest intra-driver spacing error of all models (Fig. 7)"]
    assert lowest[-1] == "contradicted" and "behind IDM" in lowest[3]
    assert rows["DDPGvRT is below the traditional model, IDM"][-1] == "contradicted"
    assert rows["The 1 s reaction window helps: DDPGvRT below DDPGv"][-1] == "not run"


def test_too_few_drivers_is_not_testable():
    base = np.linspace(0.2, 0.3, 4)  # 4 drivers: smallest p 0.125 even for one test
    per = {m: base + 0.01 * i for i, m in enumerate(MODELS)}
    v = _verdicts(_results(per))
    assert v["DDPGvRT is below the traditional model, IDM"] == "not testable"
    assert v["DDPGsRT is less accurate than DDPGs (why Table 3 leaves it out)"] == "not testable"


def test_rerender_writes_the_claims_from_results_json(tmp_path):
    with pytest.raises(UserError, match="no results.json"):
        rerender(tmp_path)
    (tmp_path / "results.json").write_text("{")
    with pytest.raises(UserError, match="not valid JSON"):
        rerender(tmp_path)
    (tmp_path / "results.json").write_text(json.dumps({"models": {}}))
    with pytest.raises(UserError, match="missing profile"):
        rerender(tmp_path)


def test_learners_beyond_the_paper_against_idm():
    from carfollow.report.claims import beyond_paper, beyond_paper_md

    base = np.linspace(0.2, 0.3, 14)
    per = {"ddpg_vrt": base + 0.1, "idm": base, "rnn": base + 0.05, "td3_vrt": base - 0.02, "ddpg_v_h30": base + 0.2}
    results = _results(per)
    rows = beyond_paper(results)
    assert {(r["model"], r["against"]) for r in rows} == {(m, y) for m in ("td3_vrt", "ddpg_v_h30")
                                                         for y in ("idm", "ddpg_vrt", "rnn")}
    text = beyond_paper_md(results)
    assert "**Yes**: TD3vRT beats calibrated IDM separably" in text
    per["td3_vrt"] = base + 0.02
    assert "**No**: none of the 4 learned models" in beyond_paper_md(_results(per))
    assert "not testable" in beyond_paper_md(_results({m: v[:4] for m, v in per.items()}))
    assert beyond_paper_md(_results({"ddpg_vrt": base, "idm": base + 0.1})) is None  # the paper's models only


def test_pooled_data_shows_the_interval_over_the_periods_the_tests_run_over():
    """One pooled driver (NGSIM): the tests run over periods, so the claims and the learners' table
    show each model's interval over periods, never an empty one over the single driver; the speed
    claim, which would need per-period speed errors (not kept on pooled data), says so."""
    from carfollow.report.claims import beyond_paper_md

    base = np.linspace(0.2, 0.3, 14)
    results = _results({"ddpg_vrt": base + 0.1, "idm": base, "td3_vrt": base + 0.05})
    comp = results["comparison"]
    comp["unit"], comp["paired_speed"] = "period", []
    for _m, c in comp["ci"].items():
        c["period_spacing_rmspe"] = {**c["intra_spacing_rmspe"], "low": 0.11, "high": 0.99}
        for key in ("intra_spacing_rmspe", "intra_speed_rmspe"):  # one driver: no interval over drivers
            c[key] = {"mean": c[key]["mean"], "low": float("nan"), "high": float("nan")}
    rows = {r[0]: r for r in claims(results)}
    lowest = rows["DDPGvRT has the lowest intra-driver spacing error of all models (Fig. 7)"]
    assert "[0.110, 0.990]" in lowest[2] and "–" not in lowest[2]
    speed = rows["DDPGvRT has the lowest intra-driver speed error of all models (Fig. 7)"]
    assert "per-period speed errors" in speed[2] and speed[-1] == "not run"
    figure = rows["DDPGvRT's spacing and speed errors are 18 % and 5 % (abstract)"]
    assert figure[2].startswith("spacing 0.350, speed") and "[" not in figure[2]   # the pooled value, no interval
    table = beyond_paper_md(results)
    assert "[0.110, 0.990]" in table and "[–, –]" not in table
