"""Traffic measures: IDM's linear string-stability condition, ring waves, the mix, platoon replay."""

import math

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


def test_string_stable_and_unstable_idm_classified():
    cfg = StringStabilityConfig(speeds=[5.0, 10.0], n_vehicles=10, warmup=30.0, duration=180.0,
                                sine_periods=[30.0, 60.0])
    unstable, stable = string_stability_many([IDMPolicy(torch.tensor([UNSTABLE])), IDMPolicy(torch.tensor([STABLE]))], cfg)
    assert [r["verdict"] for r in unstable] == ["unstable", "unstable"]
    assert [r["verdict"] for r in stable] == ["stable", "stable"]
    for r in stable:  # a stable platoon damps every perturbation from vehicle to vehicle
        assert all(e["growth"] < 1.0 for e in r["perturbations"].values())
    for r in unstable:  # the long-period oscillation grows
        assert r["perturbations"]["sine 60 s"]["growth"] > 1.01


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
            "string_stability.sine_periods=[20.0]", "ring.duration=120", "ring.transient=60",
            "mix.shares=[0.0,1.0]", "mix.densities=[60.0,95.65]", "mix.draws=1",
            f"platoon.path={tmp_path / 'platoons'}", "platoon.runs=2", "platoon.seconds=30", "platoon.split=all"])
    res = run(cfg, report)
    text = (report / "TRAFFIC.md").read_text()
    for heading in ("## String stability", "## Stop-and-go waves on the ring", "## Traffic mix", "## Platoon replay"):
        assert heading in text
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
