"""The report's first lines state what ran, from the resolved configuration (an override shows
there, not only in the config dump), and a run of a subset of models gets defaults that follow it."""

from __future__ import annotations

from hydra import compose, initialize_config_dir

from carfollow.data import Dataset
from carfollow.report.writer import figure6_model, what_ran_md
from carfollow.reproduce import what_ran
from carfollow.train import CONF_DIR

from .helpers import consistent_period


def _ds() -> Dataset:
    return Dataset([consistent_period(d, f"{d}-{i}", split="validation" if i >= 3 else "calibration", seed=i)
                    for d in ("a", "b") for i in range(4)])


def _ran(*overrides: str) -> dict:
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="reproduce", overrides=["experiment=tiny", *overrides])
        return what_ran(cfg, _ds())


def test_the_header_names_the_resolved_settings_and_follows_an_override():
    plain, tweaked = _ran(), _ran("overrides.ddpg.episodes=3", "seeds=[4]")
    assert plain["models"]["ddpg_vrt"]["settings"]["episodes"] == 2  # the tiny profile's
    assert tweaked["models"]["ddpg_vrt"]["settings"]["episodes"] == 3
    line = what_ran_md(tweaked)
    assert line.startswith("**What ran** (from the resolved configuration): 2 drivers, 8 periods "
                           "(6 calibration / 2 validation); seed 4;")
    assert "DDPGs, DDPGv, DDPGvRT, DDPGsRT: 3 DDPG episodes (replay start 200, 70 periods per episode)" in line
    assert "IDM: GA population 8, at most 3 generations (stall 2), 1 run" in line
    assert "NNa, NNaRT: 3 epochs" in line and "RNN: 2 epochs" in line and "Loess: span 0.4" in line
    assert "adaptivity: DDPGvRT of 1 driver, 2 retraining episodes" in line
    assert "2 DDPG episodes" in what_ran_md(plain) and "seeds 0, 1" in what_ran_md(plain)


def test_a_subset_of_models_gets_a_figure_6_model_that_ran():
    ran = _ran("models=[idm,zero]")
    assert list(ran["models"]) == ["idm", "zero"] and "Zero acc.: nothing to fit" in what_ran_md(ran)
    ddpg = {"kind": "ddpg"}
    assert figure6_model({"models": {"idm": {"kind": "idm"}, "ddpg_vrt": ddpg, "ddpg_v": ddpg}}, "ddpg_s") == "ddpg_v"
    assert figure6_model({"models": {"ddpg_s": ddpg}}, "ddpg_s") == "ddpg_s"
    assert figure6_model({"models": {"idm": {"kind": "idm"}}}, "ddpg_s") is None  # no DDPG ran: no Figure 6


def test_table_4_says_when_its_model_did_not_run():
    from carfollow.report.writer import table4_md

    assert "DDPGvRT, the model of the paper's Table 4, did not run" in table4_md(None, None, ran=False)
    assert "needs at least two drivers of each style" in table4_md(None, None)
