"""Traffic measures: IDM's linear string-stability condition, ring waves, the mix, platoon replay."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from carfollow.config import StringStabilityConfig
from carfollow.models.idm import IDMPolicy
from carfollow.sim.chain import Drivers, ring_start, simulate_ring
from carfollow.traffic.ring import ring_measures
from carfollow.traffic.stability import idm_linear_criterion, string_stability_many

# (v0, T, a_max, b_comf, beta, s0). Treiber & Kesting (2013, ch. 15): string stable iff
# f_v^2/2 - f_v f_dv - f_s >= 0 at equilibrium (derivation in docs/traffic.md).
UNSTABLE = (30.0, 1.0, 0.5, 1.5, 4.0, 2.0)  # small a_max, short time gap
STABLE = (30.0, 1.5, 2.0, 1.5, 4.0, 2.0)  # large a_max, longer time gap


def test_linear_criterion_of_the_two_parameter_sets():
    for v in (5.0, 10.0):
        assert idm_linear_criterion(UNSTABLE, v)["criterion"] < -0.03
        assert idm_linear_criterion(STABLE, v)["criterion"] > 0.07


def test_linear_criterion_derivatives_match_finite_differences():
    p, v = UNSTABLE, 10.0
    lin = idm_linear_criterion(p, v)
    idm = IDMPolicy(torch.tensor([p], dtype=torch.float64))
    h = 1e-5

    def acc(speed, dv, gap):
        state = torch.tensor([[[[speed, dv, gap]]]], dtype=torch.float64)
        return float(idm.act(state, None)[0])

    s = lin["gap"]
    assert abs(acc(v, 0.0, s)) < 1e-10  # the equilibrium
    assert (acc(v, 0, s + h) - acc(v, 0, s - h)) / (2 * h) == pytest.approx(lin["f_s"], rel=1e-5)
    assert (acc(v + h, 0, s) - acc(v - h, 0, s)) / (2 * h) == pytest.approx(lin["f_v"], rel=1e-5)
    assert (acc(v, h, s) - acc(v, -h, s)) / (2 * h) == pytest.approx(lin["f_dv"], rel=1e-5)


# Two sets the three-period check of 15, 30 and 60 s called stable at 20 m/s although the criterion
# is negative there (issue 26): their unstable bands peak at periods of about 95 s and 320 s.
NEAR_NEUTRAL_1 = (33.3, 1.6, 0.73, 1.67, 4.0, 2.0)  # criterion -0.0051 at 20 m/s
NEAR_NEUTRAL_2 = (33.3, 1.0, 1.0, 1.5, 4.0, 2.0)  # criterion -0.0004 at 20 m/s, peak gain 1.00001
SETS = {"unstable": UNSTABLE, "stable": STABLE, "near_neutral_1": NEAR_NEUTRAL_1, "near_neutral_2": NEAR_NEUTRAL_2}


@pytest.fixture(scope="module")
def default_verdicts():
    """The default StringStabilityConfig (speeds 5-20 m/s, 17 periods of 10-600 s) on the four sets."""
    pols = [IDMPolicy(torch.tensor([p], dtype=torch.float64)) for p in SETS.values()]
    return dict(zip(SETS, string_stability_many(pols, StringStabilityConfig())))


def test_near_neutral_idm_sets_are_unstable_at_20_m_s_with_the_default_config(default_verdicts):
    for name in ("near_neutral_1", "near_neutral_2"):
        at20 = next(r for r in default_verdicts[name] if r["speed"] == 20.0)
        assert idm_linear_criterion(SETS[name], 20.0)["criterion"] < 0
        assert at20["verdict"] == "unstable", name
        assert at20["sweep"]["peak_gain"] > 1.0 + 1e-6
    deep = next(r for r in default_verdicts["near_neutral_2"] if r["speed"] == 20.0)["sweep"]
    assert 200.0 < deep["peak_period"] < 500.0 and deep["peak_gain"] < 1.0001  # a long, shallow band


def test_idm_verdict_is_the_sign_of_the_linear_criterion_at_every_speed(default_verdicts):
    for name, rows in default_verdicts.items():
        assert [r["speed"] for r in rows] == [5.0, 10.0, 15.0, 20.0]
        for r in rows:
            criterion = idm_linear_criterion(SETS[name], r["speed"])["criterion"]
            assert r["verdict"] == ("stable" if criterion >= 0 else "unstable"), (name, r["speed"], criterion)


def test_stable_set_damps_every_period_of_the_band(default_verdicts):
    for r in default_verdicts["stable"]:
        assert r["verdict"] == "stable" and r["collisions"] == 0
        assert max(r["sweep"]["gains"]) < 1.0 and r["pulse"]["growth"] < 1.0
        assert r["sweep"]["peak_period"] == 600.0  # gains rise towards 1 only for ever longer waves


def test_sweep_equals_the_linearised_transfer_function(default_verdicts):
    # the simulated sweep (0.01 m/s) against the exact transfer function of the linearised discrete
    # update: the nonlinear part is O(amplitude^2), below 1e-7 at every peak within 1% of 1
    for rows in default_verdicts.values():
        for r in rows:
            sim, lin = np.array(r["sweep"]["gains"]), np.array(r["linear"]["gains"])
            assert np.abs(sim - lin).max() < 2e-5
            j = int(np.argmax(sim))
            if abs(sim[j] - 1.0) < 0.01:  # a near-neutral peak: where the verdict is decided
                assert abs(sim[j] - lin[j]) < 1e-7
            assert r["linear"]["peak_gain"] >= r["sweep"]["peak_gain"] - 1e-7  # the dense grid finds the true peak


def test_linearised_transfer_function_of_the_idm_matches_the_continuous_theory():
    # at long periods the discrete update is the continuous model: |G| = |f_s + i w f_dv| / |f_s - w^2 + i w (f_dv - f_v)|
    from carfollow.traffic.stability import linear_transfer

    lin = idm_linear_criterion(UNSTABLE, 10.0)
    res = linear_transfer(IDMPolicy(torch.tensor([UNSTABLE], dtype=torch.float64)), 10.0, lin["gap"], [300.0, 600.0])
    for P, g in zip((300.0, 600.0), res["gains"]):
        w = 2 * math.pi / P
        cont = abs(complex(lin["f_s"], w * lin["f_dv"]) / complex(lin["f_s"] - w * w, w * (lin["f_dv"] - lin["f_v"])))
        assert g == pytest.approx(cont, abs=2e-5)
    lags, chans = np.array(res["jacobian"]).shape
    assert (lags, chans) == (1, 3)
    assert np.array(res["jacobian"])[0] == pytest.approx([lin["f_v"], lin["f_dv"], lin["f_s"]], rel=1e-6)


def test_reaction_time_and_recurrent_policies_get_a_sweep():
    from carfollow.models.nets import BatchedMLP, generators
    from carfollow.models.nna import MLPPolicy
    from carfollow.models.rnn import RNNNet, RNNPolicy

    cfg = StringStabilityConfig(speeds=[10.0], band=[20.0, 200.0], band_points=3, settle=60.0, cycles=1,
                                warmup=20.0, duration=60.0, n_vehicles=3)
    rt = MLPPolicy(BatchedMLP(1, 30, 20, 1, generators([2])).requires_grad_(False), 10, 3.0)
    rnn = RNNPolicy(RNNNet(1, 8, generators([5])).requires_grad_(False), 3.0)
    rt_res, rnn_res = (r[0] for r in string_stability_many([rt, rnn], cfg))
    for r in (rt_res, rnn_res):
        assert len(r["sweep"]["gains"]) == 3 and r["verdict"] in ("stable", "unstable", "unresponsive")
    assert np.array(rt_res["linear"]["jacobian"]).shape == (10, 3)  # a lag per step of the 1 s window
    assert rnn_res["linear"] is None  # recurrent memory: no finite window to linearise


def test_a_follower_that_ignores_its_leader_is_unresponsive_not_stable():
    from carfollow.models.zero import ZeroPolicy

    # its equilibrium gap is the grid's 0.5 m: perturbations small enough not to close it
    cfg = StringStabilityConfig(speeds=[10.0], band=[20.0, 60.0], band_points=2, settle=30.0, cycles=1,
                                warmup=10.0, duration=30.0, n_vehicles=2, pulse_decel=0.005)
    (r,) = string_stability_many([ZeroPolicy()], cfg)[0]
    assert r["sweep"]["peak_gain"] == 0.0 and r["collisions"] == 0
    assert r["verdict"] == "unresponsive"


def test_band_periods_are_log_spaced_whole_steps():
    from carfollow.traffic.stability import band_periods

    periods = band_periods(StringStabilityConfig())
    assert periods[0] == 10.0 and periods[-1] == 600.0 and len(periods) == 17
    assert all(abs(p * 10 - round(p * 10)) < 1e-9 for p in periods)
    ratios = np.diff(np.log(periods))
    assert ratios.max() - ratios.min() < 0.01
    with pytest.raises(ValueError, match="band"):
        band_periods(StringStabilityConfig(band=[600.0, 10.0]))


def test_ring_waves_form_only_for_the_unstable_idm():
    N, L = 22, 230.0
    pols = [IDMPolicy(torch.tensor([UNSTABLE])), IDMPolicy(torch.tensor([STABLE]))]
    drivers = Drivers(pols, torch.tensor([[0] * N, [1] * N]))
    speed0, spacing0 = ring_start(drivers, L, 5.0, kick=1.0)
    roll = simulate_ring(drivers, L, speed0, spacing0, steps=3001)
    unstable, stable = ring_measures(roll, transient=200.0, threshold=0.5)
    assert unstable["formed"] and not stable["formed"]
    assert unstable["amplitude"] > 1.0 and stable["amplitude"] < 0.05
    assert math.isnan(stable["wave_speed_kmh"]) and math.isnan(stable["formed_at"])
    assert -40.0 < unstable["wave_speed_kmh"] < 0.0  # stop-and-go waves travel upstream
    assert unstable["density"] == pytest.approx(1000 * 22 / 230)
    assert unstable["flow"] == pytest.approx(unstable["density"] * unstable["mean_speed"] * 3.6)


def test_wave_speed_of_a_known_travelling_wave():
    # v_i(t) = 5 + sin(w (t - i tau)): a wave reaching each vehicle tau s after the one ahead, once
    # round the ring per N tau s (so vehicle 0 also meets it tau s after vehicle N - 1)
    from carfollow.traffic.ring import wave_speed

    N, L, dt, tau = 20, 400.0, 0.1, 2.5
    t = np.arange(3000) * dt
    w = 2 * np.pi / (N * tau)
    speed = 5.0 + np.sin(w * (t[None, :] - tau * np.arange(N)[:, None]))
    assert wave_speed(speed, L, dt) == pytest.approx(5.0 - (L / N) / tau, abs=0.05)


def write_i80_fixture(folder):
    """A small NGSIM I-80 extract (feet, as the real one): in one file, vehicle 2 follows 1 and 3
    follows 2 with overlapping times (one chain of two followers), 5 follows 4 (no chain), and in a
    second file 7 follows 6 while 8 follows 7 only after 7's pair has ended (no overlap, no chain)."""
    import pandas as pd

    ft = 0.3048
    folder.mkdir(parents=True)
    rows = []
    for src, fol, lead, t0, t1, v in (("a", 2, 1, 10.0, 40.0, 8.0), ("a", 3, 2, 15.0, 50.0, 8.0),
                                       ("a", 5, 4, 10.0, 30.0, 6.0), ("b", 7, 6, 0.0, 20.0, 5.0),
                                       ("b", 8, 7, 25.0, 45.0, 5.0)):
        t = np.round(np.arange(t0, t1 + 1e-9, 0.1), 1)
        speed = np.full(len(t), v / ft) + 0.1 * np.sin(t)  # the same car's speed in both of its pairs
        name = f"{src}_f{fol}_l{lead}.csv"
        pd.DataFrame({"t": t, "v_follower": speed, "v_leader": speed, "spacing": np.full(len(t), 15.0 / ft)}).to_csv(
            folder / name, index=False)
        rows.append({"src": src, "follower": fol, "leader": lead, "split": "train", "path": name, "units": "ft",
                     "t_start": t0, "t_end": t1})
    pd.DataFrame(rows).to_csv(folder / "manifest.csv", index=False)
    return folder


def test_i80_chains_are_found_cut_to_their_common_window_and_replayed(tmp_path):
    from carfollow.traffic.ngsim_chains import find_chains, replay_chains

    chains = find_chains(write_i80_fixture(tmp_path / "i80"))
    assert len(chains) == 1
    (chain,) = chains
    assert [p.period for p in chain] == ["a:2-1", "a:3-2"] and [p.platoon_position for p in chain] == [1, 2]
    assert all(p.t0 == 15.0 and len(p) == 251 for p in chain)  # 15-40 s: both pairs cover it
    np.testing.assert_allclose(chain[1].v_leader, chain[0].v_follower)  # vehicle 2 in both pairs
    assert find_chains(tmp_path / "i80", min_seconds=30.0) == []  # the window is 25 s
    res = replay_chains({"d1": IDMPolicy(torch.tensor([STABLE], dtype=torch.float64))}, chains)
    assert res["mode"].startswith("each driver") and res["chains"] == 1 and res["followers"] == [2]
    first, second = res["by_position"][1], res["by_position"][2]
    for k, v in first["closed"].items():  # position 1 follows the replayed first car either way
        assert v == pytest.approx(first["open"][k], rel=1e-9, abs=1e-12), k
    assert second["closed"]["spacing_rmse"] > 0 and second["chains"] == 1
    with pytest.raises(FileNotFoundError, match="manifest"):
        find_chains(tmp_path / "nowhere")


I80 = Path(__file__).resolve().parents[2] / "shared" / "data" / "ngsim_i80"


@pytest.mark.skipif(not (I80 / "manifest.csv").exists(), reason="NGSIM I-80 data not present (../shared/data)")
def test_real_i80_pairs_form_five_chains():
    from carfollow.traffic.ngsim_chains import find_chains

    chains = find_chains(I80)
    assert [len(c) for c in chains] == [3, 2, 2, 2, 2]
    assert all(len({p.t0 for p in c}) == 1 and len(c[0]) * 0.1 > 50 for c in chains)
    for c in chains:
        for ahead, p in zip(c, c[1:]):
            assert np.abs(p.v_leader - ahead.v_follower).max() < 1e-9  # the same NGSIM vehicle


def test_traffic_job_writes_the_report_section(tmp_path):
    # Two IDM "drivers" (one per style) and a results.json as a reproduce run leaves them; the
    # job runs every stage small and writes TRAFFIC.md with its figures beside it.
    import json

    from hydra import compose, initialize_config_dir

    from carfollow.config import register_configs
    from carfollow.models.checkpoint import save_checkpoint
    from carfollow.traffic.job import run
    from carfollow.train import CONF_DIR

    report = tmp_path / "report"
    ckpts = {}
    for d, p in (("D01", STABLE), ("D02", UNSTABLE)):
        ckpts[d] = str(save_checkpoint(report / "models" / f"{d}.pt", "idm", {
            "params": torch.tensor(p, dtype=torch.float64), "min_spacing": 0.1, "max_deceleration": 9.0}))
    data = {"name": "synthetic", "path": str(tmp_path / "data"), "synth": {"drivers": 2, "periods": 10,
            "calibration": 7, "seed": 3}}
    (report / "results.json").write_text(json.dumps({
        "profile": "test", "styles": {"D01": "conservative", "D02": "aggressive"},
        "models": {"idm": {"kind": "idm", "checkpoints": ckpts}}, "config": {"data": data}}))
    register_configs()
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        cfg = compose("traffic", overrides=[
            f"report={report}", f"paths.root={tmp_path}", "progress=false",
            "string_stability.speeds=[8.0]", "string_stability.duration=60", "string_stability.warmup=10",
            "string_stability.band=[20.0,40.0]", "string_stability.band_points=2", "string_stability.settle=30", "ring.duration=120", "ring.transient=60",
            "mix.shares=[0.0,1.0]", "mix.densities=[60.0,95.65]", "mix.draws=1",
            f"platoon.path={tmp_path / 'platoons'}", "platoon.runs=2", "platoon.seconds=30", "platoon.split=all",
            f"platoon.real={write_i80_fixture(tmp_path / 'i80')}"])
    res = run(cfg, report)
    text = (report / "TRAFFIC.md").read_text()
    for heading in ("## String stability", "## Stop-and-go waves on the ring", "## Traffic mix", "## Platoon replay",
                    "## Real platoons: NGSIM I-80 chains"):
        assert heading in text
    assert res["real_platoons"]["chains"] == 1 and set(res["real_platoons"]["models"]) == {"idm"}
    assert "Sugiyama et al. (2008) observed" in text
    assert (report / "figures" / "traffic_ring_idm.png").stat().st_size > 1000
    assert (report / "figures" / "traffic_fundamental.png").stat().st_size > 1000
    per = res["models"]["idm"]["string_stability"]
    assert per["D01"][0]["verdict"] == "stable" and per["D02"][0]["verdict"] == "unstable"
    assert {r["share"] for r in res["mix"]["summary"]} == {0.0, 1.0}
    assert set(res["platoon"]["models"]["idm"]["closed"]) == {"D01", "D02"}
    assert json.loads((report / "traffic.json").read_text())["profile"] == "test"
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        with pytest.raises(Exception, match="not_a_key"):
            compose("traffic", overrides=["ring.not_a_key=1"])
