"""SUMO interoperability: the vType export (no SUMO needed) and, with libsumo, SUMO's trajectories
against the package's own simulator on the same replayed leaders and on a ring."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from carfollow.data.dataset import Period, PeriodBatch
from carfollow.models import load_policy, save_checkpoint
from carfollow.models.idm import PARAM_NAMES, IDMPolicy
from carfollow.models.nets import BatchedMLP, generators
from carfollow.models.rnn import RNNNet
from carfollow.sim.simulator import simulate
from carfollow.sumo import archetype_params, checkpoint_params, idm_vtype, sumo_options, write_vtypes
from tests.helpers import leader_profile

AGGRESSIVE = {"v0": 33.0, "T": 0.9, "a_max": 2.0, "b_comf": 2.5, "beta": 4.0, "s0": 1.5}
CONSERVATIVE = {"v0": 25.0, "T": 1.8, "a_max": 0.9, "b_comf": 1.4, "beta": 6.0, "s0": 3.0}
TOL = 1e-6  # m and m/s: the bound (measured ~1e-12, docs/sumo.md)


def sumo_required():
    return pytest.importorskip("libsumo", reason="SUMO tests need the optional extra: make setup-sumo")


# ---- export (pure XML) -----------------------------------------------------------------------

def test_vtype_maps_every_idm_parameter_to_sumo_names_and_units(tmp_path):
    path = write_vtypes(tmp_path / "types.xml", {"d1": AGGRESSIVE, "d2": [CONSERVATIVE[k] for k in PARAM_NAMES]},
                        step_length=0.1, max_deceleration=9.0)
    types = {t.get("id"): t.attrib for t in ET.parse(path).getroot().iter("vType")}
    assert set(types) == {"d1", "d2"}
    t = types["d1"]
    assert t["carFollowModel"] == "IDM"
    assert {k: float(t[a]) for k, a in (("v0", "desiredMaxSpeed"), ("T", "tau"), ("a_max", "accel"),
                                        ("b_comf", "decel"), ("beta", "delta"), ("s0", "minGap"))} == AGGRESSIVE
    assert float(t["stepping"]) == 0.1 and float(t["emergencyDecel"]) == 9.0
    assert t["speedDev"] == "0" and t["speedFactor"] == "1" and t["collisionMinGapFactor"] == "0"
    assert float(t["maxSpeed"]) > AGGRESSIVE["v0"]
    assert float(types["d2"]["tau"]) == CONSERVATIVE["T"]
    with pytest.raises(FileExistsError, match="not overwriting"):
        write_vtypes(path, {"d1": AGGRESSIVE})


def test_vtype_rejects_bad_parameters_and_steps():
    with pytest.raises(ValueError, match="missing"):
        idm_vtype("x", {k: v for k, v in AGGRESSIVE.items() if k != "s0"})
    with pytest.raises(ValueError, match="finite and positive"):
        idm_vtype("x", {**AGGRESSIVE, "T": float("nan")})
    with pytest.raises(ValueError, match="milliseconds"):
        sumo_options(0.00005)
    assert sumo_options(0.1) == ["--step-length", "0.1", "--step-method.ballistic", "true"]


def test_replay_rejects_bad_requests_before_starting_sumo(tmp_path):
    from carfollow.sumo.replay import replay

    (tmp_path / "mine.xml").write_text("<additional/>")
    with pytest.raises(FileExistsError, match="not empty"):
        replay(periods(n=1, T=20), idm_params=AGGRESSIVE, folder=tmp_path)
    assert (tmp_path / "mine.xml").read_text() == "<additional/>"
    with pytest.raises(ValueError, match="exactly one"):
        replay(periods(n=1, T=20))


def test_archetype_is_the_median_of_its_drivers(tmp_path):
    drivers = {"a": AGGRESSIVE, "b": {**AGGRESSIVE, "T": 0.5, "v0": 41.7}, "c": {**AGGRESSIVE, "T": 1.1},
               "d": CONSERVATIVE}
    styles = {"a": "aggressive", "b": "aggressive", "c": "aggressive", "d": "conservative"}
    arch = archetype_params(drivers, styles)
    assert arch["aggressive"]["T"] == 0.9 and arch["aggressive"]["v0"] == 33.0
    assert arch["conservative"] == CONSERVATIVE
    with pytest.raises(ValueError, match="no driving style"):
        archetype_params(drivers, {"a": "aggressive"})
    ckpt = save_checkpoint(tmp_path / "d.pt", "idm", {
        "params": torch.tensor([[AGGRESSIVE[k] for k in PARAM_NAMES]], dtype=torch.float64),
        "min_spacing": 0.1, "max_deceleration": 9.0})
    assert checkpoint_params(ckpt) == {"params": AGGRESSIVE, "max_deceleration": 9.0}


def test_cli_exports_drivers_and_styles(tmp_path, capsys):
    import json

    from carfollow.sumo.__main__ import main

    paths = []
    for name, params in (("7", AGGRESSIVE), ("9", CONSERVATIVE), ("12", {**CONSERVATIVE, "T": 2.2})):
        paths.append(save_checkpoint(tmp_path / f"{name}.pt", "idm", {
            "params": torch.tensor([[params[k] for k in PARAM_NAMES]], dtype=torch.float64),
            "min_spacing": 0.1, "max_deceleration": 9.0}))
    (tmp_path / "results.json").write_text(json.dumps({"styles": {"7": "aggressive", "9": "conservative",
                                                                  "12": "conservative"}}))
    assert main(["vtypes", *map(str, paths), "--out", str(tmp_path / "t.xml"),
                 "--styles", str(tmp_path / "results.json")]) == 0
    assert "--step-method.ballistic true" in capsys.readouterr().out
    types = {t.get("id"): t.attrib for t in ET.parse(tmp_path / "t.xml").getroot().iter("vType")}
    assert set(types) == {"driver-7", "driver-9", "driver-12", "style-aggressive", "style-conservative"}
    assert float(types["style-conservative"]["tau"]) == (1.8 + 2.2) / 2
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="bad.json"):
        main(["vtypes", str(paths[0]), "--out", str(tmp_path / "u.xml"), "--styles", str(tmp_path / "bad.json")])


# ---- SUMO against the package's simulator ------------------------------------------------------

def periods(seed: int = 3, n: int = 3, T: int = 300, stop: bool = True, gap: float = 12.0) -> PeriodBatch:
    """Synthetic leaders (the first braking to a stop if ``stop``), followers started 2 m/s over or under."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        v = leader_profile(rng, T)
        if i == 0 and stop:
            v = np.concatenate([v[: T // 2], np.maximum(v[T // 2] - 0.3 * np.arange(1, T - T // 2 + 1), 0.0)])
        out.append(Period("d", f"p{i}", "calibration", v, np.r_[v[0] + (2.0 if i % 2 else -2.0), np.zeros(T - 1)],
                          np.r_[gap + 6 * i, np.zeros(T - 1)]))
    return PeriodBatch.from_periods(out, dtype=torch.float64)


def assert_same(sumo: dict, roll, min_speed_std: float = 0.3) -> float:
    ours_v, ours_s = roll.speed[0].numpy(), roll.spacing[0].numpy()
    assert not bool(roll.collided.any()), "the reference rollout collided: pick a calmer set-up"
    assert ours_v.std(axis=1).min() > min_speed_std  # the followers do react: a real comparison
    dv = np.abs(sumo["speed"] - ours_v).max()
    ds = np.abs(sumo["spacing"] - ours_s).max()
    assert dv < TOL and ds < TOL, (dv, ds)
    return max(dv, ds)


def test_sumo_idm_equals_the_simulator_on_replayed_leaders():
    sumo_required()
    from carfollow.sumo.replay import replay

    batch = periods()
    assert (batch.v_leader[0] == 0).any()  # the stop is in the test
    for params in (AGGRESSIVE, CONSERVATIVE):
        ours = simulate(IDMPolicy(torch.tensor([[params[k] for k in PARAM_NAMES]], dtype=torch.float64)), batch)
        assert_same(replay(batch, idm_params=params), ours)


def test_wrong_sumo_settings_are_detected(monkeypatch):
    """The comparison can fail: under SUMO's default (Euler) position update the gap is not Eq. 3's."""
    sumo_required()
    from carfollow.sumo import session
    from carfollow.sumo.replay import replay

    batch = periods(n=1)
    ours = simulate(IDMPolicy(torch.tensor([[AGGRESSIVE[k] for k in PARAM_NAMES]], dtype=torch.float64)), batch)
    monkeypatch.setattr(session, "sumo_options", lambda dt: ["--step-length", repr(dt)])
    out = replay(batch, idm_params=AGGRESSIVE)
    assert np.abs(out["spacing"] - ours.spacing[0].numpy()).max() > 0.01


def test_stepping_makes_coarser_steps_equal_too(monkeypatch):
    """At dt = 0.5 s SUMO's default IDM stepping (0.25 s) would take two sub-steps; the export's one."""
    sumo_required()
    from carfollow.sumo import vtypes
    from carfollow.sumo.replay import replay

    batch = periods(n=2, T=120)
    ours = simulate(IDMPolicy(torch.tensor([[AGGRESSIVE[k] for k in PARAM_NAMES]], dtype=torch.float64)), batch, dt=0.5)
    assert_same(replay(batch, idm_params=AGGRESSIVE, dt=0.5), ours)
    exported = vtypes.idm_vtype
    monkeypatch.setattr(vtypes, "idm_vtype", lambda *a, **k: {n: v for n, v in exported(*a, **k).items()
                                                              if n != "stepping"})
    sumo = replay(batch, idm_params=AGGRESSIVE, dt=0.5)
    assert np.abs(sumo["spacing"] - ours.spacing[0].numpy()).max() > 0.05


def test_sumo_zeroes_creeping_speeds_below_its_threshold():
    """A documented difference (docs/sumo.md): SUMO sets a new speed under 1e-4 dt m/s to 0
    (MSVehicle's NUMERICAL_EPS_SPEED), so its IDM never creeps off from rest when Eq. 1 gives less."""
    sumo_required()
    from carfollow.sumo.replay import replay

    T = 100
    for rel, creeps in ((1e-6, False), (1e-3, True)):  # the gap exceeds s0 by this fraction
        batch = PeriodBatch.from_periods([Period("d", "p", "calibration", np.zeros(T), np.zeros(T),
                                                 np.full(T, AGGRESSIVE["s0"] * (1 + rel)))], dtype=torch.float64)
        ours = simulate(IDMPolicy(torch.tensor([[AGGRESSIVE[k] for k in PARAM_NAMES]], dtype=torch.float64)), batch)
        sumo = replay(batch, idm_params=AGGRESSIVE)
        assert 0 < ours.speed[0, 0, 1] < 1e-5 if not creeps else ours.speed[0, 0, 1] > 1e-5
        assert (sumo["speed"][0, 1] > 0) == creeps


def test_sumo_idm_caps_the_speed_at_v0_and_says_so():
    """The other documented difference: above v0 SUMO brakes at max(decel, 1.5) m/s^2, not by Eq. 1."""
    sumo_required()
    from carfollow.sumo.replay import SumoDeviation, replay

    T = 50
    batch = PeriodBatch.from_periods([Period("d", "p", "calibration", np.full(T, 35.0), np.r_[27.0, np.zeros(T - 1)],
                                             np.r_[100.0, np.zeros(T - 1)])], dtype=torch.float64)
    ours = simulate(IDMPolicy(torch.tensor([[CONSERVATIVE[k] for k in PARAM_NAMES]], dtype=torch.float64)), batch)
    with pytest.warns(SumoDeviation, match="desired speed"):
        sumo = replay(batch, idm_params=CONSERVATIVE)
    np.testing.assert_allclose(np.diff(sumo["speed"][0, :6]) / 0.1, -1.5, atol=1e-9)
    assert np.abs(sumo["speed"][0] - ours.speed[0, 0].numpy()).max() > 0.5


def _nna_checkpoint(path, history: int, seed: int):
    net = BatchedMLP(1, 3 * history, 30, 1, generators([seed]))
    return save_checkpoint(path, "nna", {"net": {k: v.detach().clone() for k, v in net.state_dict().items()},
                                         "history": history, "hidden": 30, "action_bound": 3.0})


def _rnn_checkpoint(path, seed: int):
    net = RNNNet(1, 60, generators([seed]))
    return save_checkpoint(path, "rnn", {"net": {k: v.detach().clone() for k, v in net.state_dict().items()},
                                         "hidden": 60, "action_bound": 3.0})


@pytest.mark.parametrize("kind", ["nna", "nna_rt", "rnn", "idm"])
def test_learned_policy_drives_sumo_as_in_the_simulator(tmp_path, kind):
    sumo_required()
    from carfollow.sumo.replay import replay

    if kind == "nna":
        ckpt = _nna_checkpoint(tmp_path / "n.pt", 1, seed=1)
    elif kind == "nna_rt":
        ckpt = _nna_checkpoint(tmp_path / "n.pt", 10, seed=2)
    elif kind == "rnn":
        ckpt = _rnn_checkpoint(tmp_path / "r.pt", seed=3)
    else:
        ckpt = save_checkpoint(tmp_path / "i.pt", "idm", {
            "params": torch.tensor([[CONSERVATIVE[k] for k in PARAM_NAMES]], dtype=torch.float64),
            "min_spacing": 0.1, "max_deceleration": 9.0})
    batch = periods(seed=5, T=150, stop=False, gap=40.0)
    policy = load_policy(ckpt)
    assert_same(replay(batch, policy=policy), simulate(policy, batch), min_speed_std=0.05)


# ---- the ring --------------------------------------------------------------------------------

def test_sumo_ring_circulates_and_equals_the_package_kinematics():
    sumo_required()
    from carfollow.sim.simulator import kinematic_step
    from carfollow.sumo import sumo_ring_idm

    n, L, length = 22, 230.0, 5.0
    out = sumo_ring_idm(n, L, 90.0, 0.1, {**AGGRESSIVE, "perturbation": 2.0, "length": length})
    steps = 900
    assert out["vehicle_steps"] == n * steps and out["speed"].shape == (steps + 1, n)
    assert out["seconds"] > 0 and out["step_seconds"] + out["read_seconds"] <= out["seconds"]
    assert 0 < out["step_cpu_seconds"] and 0 < out["read_cpu_seconds"]
    laps = (out["position"][-1] - out["position"][0]) / L
    assert laps.min() > 1.0  # every vehicle went round at least once
    np.testing.assert_allclose(out["gap"].sum(axis=1), L - n * length, atol=1e-9)  # the ring is closed
    # The same ring stepped by the package's Eq. 1-3 (IDMPolicy + kinematic_step), vehicle i behind i-1.
    policy = IDMPolicy(torch.tensor([[AGGRESSIVE[k] for k in PARAM_NAMES]], dtype=torch.float64))
    v = torch.as_tensor(out["speed"][0]).reshape(1, n)
    S = torch.as_tensor(out["gap"][0]).reshape(1, n)
    dv = torch.roll(v, 1, dims=1) - v
    speeds, gaps = [v], [S]
    for _ in range(steps):
        acc, _ = policy.act(torch.stack([v, dv, S], dim=-1).unsqueeze(-2), None)
        v_next = kinematic_step(v, dv, S, v, acc)[0]  # the new speeds first: each leader's is needed
        v, dv, S = kinematic_step(v, dv, S, torch.roll(v_next, 1, dims=1), acc)
        speeds.append(v)
        gaps.append(S)
    speeds, gaps = torch.cat(speeds).numpy(), torch.cat(gaps).numpy()
    assert speeds.std(axis=0).max() > 0.1  # the perturbation moves the vehicles
    assert np.abs(out["speed"] - speeds).max() < TOL
    assert np.abs(out["gap"] - gaps).max() < TOL


WAVES = {"v0": 30.0, "T": 1.0, "a_max": 0.5, "b_comf": 1.5, "beta": 4.0, "s0": 2.0}  # string unstable: stop-and-go


def test_sumo_ring_with_waves_parts_from_the_package_only_by_its_next_edge_leaders():
    # 600 s of stop-and-go on SUMO's two-edge ring. SUMO also brakes for the rearmost vehicle of the
    # next edge while a vehicle and its leader share an edge (carfollow/sumo/next_edge.py): with that
    # one rule added the package's IDM is SUMO to rounding; without it the rings part at 118.2 s and
    # end 1.03 m apart (docs/sumo.md pins these figures).
    sumo_required()
    from carfollow.sumo import sumo_ring_idm
    from carfollow.sumo.next_edge import ring_agreement

    n, L = 22, 230.0
    out = sumo_ring_idm(n, L, 600.0, 0.1, {**WAVES, "perturbation": 2.0})
    agree = ring_agreement(out, WAVES, L)
    assert agree["speed_std"] > 1.0 and out["speed"].min() == 0.0  # waves, with full stops
    rule, plain = agree["next_edge_leaders"], agree["package"]
    assert rule["position"] < 1e-9 and rule["gap"] < 1e-9 and rule["speed"] < 1e-9 and rule["first_time"] is None
    assert rule["binding"] > 1000
    assert plain["first_time"] == pytest.approx(118.2, abs=0.05)
    assert 0.9 < plain["position"] < 1.2 and 0.5 < plain["gap"] < 0.9
    calm = ring_agreement(sumo_ring_idm(n, L, 90.0, 0.1, {**AGGRESSIVE, "perturbation": 2.0}), AGGRESSIVE, L)
    assert calm["package"]["position"] < 1e-9 and calm["next_edge_leaders"]["binding"] == 0


def test_sumo_runs_several_identical_rings_in_one_simulation():
    # bench_traffic's R rings against R rings: each ring of the batch is the single ring
    sumo_required()
    from carfollow.sumo import sumo_ring_idm

    one = sumo_ring_idm(22, 230.0, 20.0, 0.1, {**WAVES, "perturbation": 2.0})
    three = sumo_ring_idm(22, 230.0, 20.0, 0.1, {**WAVES, "perturbation": 2.0}, rings=3)
    assert three["speed"].shape == (201, 3, 22) and three["vehicle_steps"] == 3 * 22 * 200
    for r in range(3):
        np.testing.assert_allclose(three["gap"][:, r], one["gap"], atol=1e-9)
        np.testing.assert_allclose(three["speed"][:, r], one["speed"], atol=1e-12)
    with pytest.raises(ValueError, match="rings"):
        sumo_ring_idm(22, 230.0, 20.0, 0.1, WAVES, rings=0)
