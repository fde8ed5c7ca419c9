"""One stepping core (issue 28): the open loop, platoons, rings and data_synth's platoon runs are all
``simulator.step_vehicles``, and each equals a hand-rolled reference of Eq. 3 bit for bit."""

import numpy as np
import pytest
import torch

from carfollow.data.dataset import DT, Period, PeriodBatch
from carfollow.models.ddpg.networks import DDPGPolicy
from carfollow.models.idm import IDMPolicy
from carfollow.models.nets import BatchedMLP, generators
from carfollow.sim import leaders, simulate
from carfollow.sim.chain import Drivers, ring_start, simulate_platoon, simulate_ring
from carfollow.sim.simulator import Group, advance_gap, advance_speed, kinematic_step, step_vehicles

from .helpers import leader_profile

IDM = torch.tensor([[30.0, 1.4, 1.2, 1.8, 4.0, 2.0]])


def policies():
    return {"idm": IDMPolicy(IDM), "ddpg_rt": DDPGPolicy(BatchedMLP(1, 30, 40, 1, generators([4])).requires_grad_(False), 10, 3.0)}


def batch(dtype=torch.float64, n=4, length=150):
    rng = np.random.default_rng(2)
    out = []
    for i in range(n):
        vl = leader_profile(rng, length - 10 * i)  # padded: the mask matters
        out.append(Period("d", f"p{i}", "calibration", vl, vl + rng.normal(0, 0.5, len(vl)),
                          np.full(len(vl), 12.0) + rng.normal(0, 2, len(vl))))
    return PeriodBatch.from_periods(out, dtype=dtype)


@pytest.mark.parametrize("kind", list(policies()))
def test_simulate_is_a_platoon_of_one_is_the_core(kind):
    policy = policies()[kind]
    b = batch()
    open_loop = simulate(policy, b)
    P, T = b.v_leader.shape
    platoon = simulate_platoon(Drivers.uniform(policy, P, 1), b.v_leader, b.v_follower[:, :1], b.spacing[:, :1],
                               mask=b.mask)
    core = step_vehicles([Group(policy, None, None)], b.v_follower[None, :, 0], b.spacing[None, :, 0], T,
                         leader=b.v_leader[None], mask=b.mask[None])
    for name in ("speed", "rel_speed", "spacing", "acceleration", "collided", "collision_step"):
        assert torch.equal(getattr(open_loop, name)[0], getattr(core, name)[0]), name
        assert torch.equal(getattr(platoon, name)[:, 0], getattr(core, name)[0]), name


def hand_rolled(policy, speed, spacing, steps, ahead_of, leader=None):
    """Eq. 3 one vehicle at a time (speeds first, then each gap behind what is ahead), history 1."""
    speed, spacing = speed.clone(), spacing.clone()
    lead = torch.stack([leader[0, i] if a < 0 else speed[a] for i, a in enumerate(ahead_of)])
    rel = lead - speed
    out = [speed.clone()]
    for t in range(steps - 1):
        acc = policy.act(torch.stack([speed, rel, spacing], dim=-1)[None, :, None, :], None)[0][0]
        speed_next = advance_speed(speed, acc)
        lead = torch.stack([leader[t + 1, i] if a < 0 else speed_next[a] for i, a in enumerate(ahead_of)])
        rel_next, spacing = advance_gap(rel, spacing, lead, speed_next)
        speed, rel = speed_next, rel_next
        out.append(speed.clone())
    return torch.stack(out, dim=-1), spacing


def test_ring_equals_a_hand_rolled_reference():
    idm = IDMPolicy(IDM)
    drivers = Drivers.uniform(idm, 1, 6)
    speed0, spacing0 = ring_start(drivers, 80.0, 5.0, kick=2.0)
    roll = simulate_ring(drivers, 80.0, speed0, spacing0, 40)
    speeds, last_gap = hand_rolled(idm, speed0[0], spacing0[0], 40, [5, 0, 1, 2, 3, 4])
    assert not torch.equal(speeds[:, 0], speeds[:, -1])  # the kick moves the ring
    assert torch.equal(roll.speed[0], speeds)
    assert torch.equal(roll.spacing[0, :, -1], last_gap)


def test_core_follows_what_each_vehicle_names():
    """Two vehicles behind replayed leaders, one behind each of them, one behind that: any ahead graph."""
    idm = IDMPolicy(IDM)
    leader = leaders.braking_pulse(torch.tensor([12.0, 14.0]), 60, start=1.0, decel=3.0, duration=2.0)
    ahead = torch.tensor([-1, 0, -1, 2, 3])
    speed0 = torch.tensor([[12.0, 12.5, 14.0, 13.0, 14.0]], dtype=torch.float64)
    spacing0 = torch.tensor([[20.0, 25.0, 22.0, 18.0, 30.0]], dtype=torch.float64)
    core = step_vehicles([Group(idm, None, None)], speed0, spacing0, 60, ahead=ahead, leader=leader)
    replayed = torch.zeros(60, 5, dtype=torch.float64)  # (T, vehicle): the speed each one sees replayed
    replayed[:, 0], replayed[:, 2] = leader[0], leader[1]
    speeds, last_gap = hand_rolled(idm, speed0[0], spacing0[0], 60, ahead.tolist(), leader=replayed)
    assert torch.equal(core.speed[0], speeds)
    assert torch.equal(core.spacing[0, :, -1], last_gap)


def test_open_loop_equals_kinematic_step_by_hand():
    idm = IDMPolicy(IDM)
    b = batch(n=1, length=30)
    roll = simulate(idm, b)
    speed, spacing = b.v_follower[:, 0], b.spacing[:, 0]
    rel = b.v_leader[:, 0] - speed
    for t in range(29):
        acc = idm.act(torch.stack([speed, rel, spacing], dim=-1)[None, :, None, :], None)[0][0]
        speed, rel, spacing = kinematic_step(speed, rel, spacing, b.v_leader[:, t + 1], acc)
        assert torch.equal(roll.speed[0, :, t + 1], speed) and torch.equal(roll.spacing[0, :, t + 1], spacing)


def test_data_synth_platoon_run_is_the_loop_it_replaced():
    """The generator's platoon run through the core equals its former own loop (kept here as the reference)."""
    from data_synth.driver import DriverBank
    from data_synth.generate import GeneratorConfig, draw_drivers
    from data_synth.platoon import _run, leader_speed

    def former_run(drivers, rng, warm, n):
        K = len(drivers)
        chain = [drivers[i] for i in rng.permutation(K)]
        vl = leader_speed(rng, warm + n, warm)
        bank = DriverBank(chain, rng, DT)
        v = np.full(K, vl[0])
        gap = np.array([d.s0 + 1.5 * d.theta * vl[0] for d in chain]) + 2.0
        speed, spacing, rel = torch.as_tensor(v), torch.as_tensor(gap), torch.zeros(K, dtype=torch.float64)
        bank.reset(gap, v, np.zeros(K))
        rec = np.empty((n, 4, K))
        for t in range(warm + n):
            ahead = np.concatenate([[vl[t]], speed.numpy()[:-1]])
            acc = bank.step(spacing.numpy(), speed.numpy(), rel.numpy(), rng.standard_normal((2, K)))
            speed_next = advance_speed(speed, torch.as_tensor(acc), DT)
            if t >= warm:
                rec[t - warm, 0], rec[t - warm, 1], rec[t - warm, 2] = ahead, speed.numpy(), spacing.numpy()
                rec[t - warm, 3] = (speed_next - speed).numpy() / DT
            if t + 1 < warm + n:
                lead_next = torch.cat([torch.as_tensor(vl[t + 1:t + 2]), speed_next[:-1]])
                rel, spacing = advance_gap(rel, spacing, lead_next, speed_next, DT)
                speed = speed_next
        return chain, rec

    gen = GeneratorConfig(drivers=4, seed=3)
    drivers = draw_drivers(gen, np.random.default_rng(3))
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(2):  # the second run starts where the first left the shared stream
        chain_a, rec_a = former_run(drivers, rng_a, 50, 200)
        chain_b, rec_b = _run(drivers, rng_b, 50, 200)
        assert [d.driver for d in chain_a] == [d.driver for d in chain_b]
        assert np.array_equal(rec_a, rec_b)
    assert rng_a.random() == rng_b.random()


def test_core_refuses_a_leader_that_does_not_fit_what_the_vehicles_name():
    idm = IDMPolicy(IDM)
    speed0 = torch.full((1, 3), 10.0, dtype=torch.float64)
    with pytest.raises(ValueError, match="2 vehicle"):
        step_vehicles([Group(idm, None, None)], speed0, speed0 + 10, 20, ahead=torch.tensor([-1, 0, -1]),
                      leader=torch.full((1, 20), 10.0, dtype=torch.float64))
    with pytest.raises(ValueError, match="ahead must name"):
        step_vehicles([Group(idm, None, None)], speed0, speed0 + 10, 20, ahead=torch.tensor([-1, 0]))
