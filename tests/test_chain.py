"""The closed-loop simulator: a platoon of one is the open-loop rollout, rings close, crashes count."""

import numpy as np
import pytest
import torch

from carfollow.data.dataset import Period, PeriodBatch
from carfollow.models.ddpg.networks import DDPGPolicy
from carfollow.models.idm import IDMPolicy
from carfollow.models.loess import GridPolicy
from carfollow.models.nets import BatchedMLP, generators
from carfollow.models.nna import MLPPolicy
from carfollow.models.rnn import RNNNet, RNNPolicy
from carfollow.models.zero import ZeroPolicy
from carfollow.sim import leaders, simulate
from carfollow.sim.chain import Drivers, equilibrium_gap, ring_start, simulate_platoon, simulate_ring

from .helpers import leader_profile


def every_kind():
    """One untrained policy of every registered kind (DDPG and NNa with and without reaction time)."""
    torch.manual_seed(0)
    grid = torch.randn(1, 5, 7, 6, generator=torch.Generator().manual_seed(3))
    return {
        "zero": ZeroPolicy(),
        "idm": IDMPolicy(torch.tensor([[30.0, 1.4, 1.2, 1.8, 4.0, 2.0]])),
        "nna": MLPPolicy(BatchedMLP(1, 3, 30, 1, generators([1])).requires_grad_(False), 1, 3.0),
        "nna_rt": MLPPolicy(BatchedMLP(1, 30, 100, 1, generators([2])).requires_grad_(False), 10, 3.0),
        "ddpg_vrt": DDPGPolicy(BatchedMLP(1, 30, 100, 1, generators([4])).requires_grad_(False), 10, 3.0),
        "rnn": RNNPolicy(RNNNet(1, 20, generators([5])).requires_grad_(False), 3.0),
        "loess": GridPolicy(grid, torch.tensor([[-5.0, 0.0, 0.0]]), torch.tensor([[5.0, 80.0, 30.0]])),
    }


def periods(n_periods=5, length=120, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_periods):
        vl = leader_profile(rng, length)
        out.append(Period("d", f"p{i}", "calibration", vl, vl + rng.normal(0, 0.5, length),
                          np.full(length, 12.0) + rng.normal(0, 2, length)))
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", list(every_kind()))
def test_platoon_of_one_is_simulate_bit_for_bit(kind, dtype):
    policy = every_kind()[kind]
    batch = PeriodBatch.from_periods(periods(), dtype=dtype)
    open_loop = simulate(policy, batch)
    P = batch.v_leader.shape[0]
    closed = simulate_platoon(Drivers.uniform(policy, P, 1), batch.v_leader, batch.v_follower[:, :1],
                              batch.spacing[:, :1], mask=batch.mask)
    for name in ("speed", "rel_speed", "spacing", "acceleration"):
        assert torch.equal(getattr(closed, name)[:, 0], getattr(open_loop, name)[0]), name
    assert torch.equal(closed.collided[:, 0], open_loop.collided[0])
    assert torch.equal(closed.collision_step[:, 0], open_loop.collision_step[0])


def test_each_follower_follows_the_simulated_vehicle_ahead():
    # Vehicle i's leader speed is vehicle i-1's simulated speed; two policies, batched by object.
    pol = every_kind()
    B, N, T = 3, 4, 120
    lead = leaders.braking_pulse(torch.tensor([8.0, 10.0, 12.0]), T, start=5.0)
    drivers = Drivers.per_vehicle([pol["idm"], pol["ddpg_vrt"], pol["idm"], pol["ddpg_vrt"]], B)
    assert len(drivers.groups()) == 2  # one act call per policy object
    roll = simulate_platoon(drivers, lead, lead[:, :1].expand(B, N).clone(), torch.full((B, N), 20.0))
    ahead = torch.cat([lead.unsqueeze(1), roll.speed[:, :-1]], dim=1)
    torch.testing.assert_close(roll.rel_speed, ahead - roll.speed, rtol=0, atol=1e-12)
    # each vehicle alone behind its (simulated) leader, open loop, gives the same trajectory
    for i in range(N):
        p = drivers.policies[i]
        alone = simulate_platoon(Drivers.uniform(p, B, 1), ahead[:, i], roll.speed[:, i, :1], roll.spacing[:, i, :1])
        # (the float32 actor batches 2B rows in the platoon, B alone: rounding of ~1e-7 m)
        torch.testing.assert_close(alone.spacing[:, 0], roll.spacing[:, i], rtol=0, atol=1e-5)
    # positions reproduce the spacings: x_ahead - x - length = spacing
    x = roll.positions()
    x_lead = torch.cat([torch.zeros(B, 1, dtype=lead.dtype),
                        torch.cumsum(0.5 * (lead[:, 1:] + lead[:, :-1]) * 0.1, dim=1)], dim=1)
    x_ahead = torch.cat([x_lead.unsqueeze(1), x[:, :-1]], dim=1)
    torch.testing.assert_close(x_ahead - x - roll.vehicle_length, roll.spacing, rtol=0, atol=1e-9)


def test_ring_closes():
    idm = every_kind()["idm"]
    B, N, L = 2, 22, torch.tensor([230.0, 300.0], dtype=torch.float64)
    drivers = Drivers.uniform(idm, B, N)
    speed0, spacing0 = ring_start(drivers, L, vehicle_length=5.0, kick=1.0)
    assert torch.allclose(spacing0.sum(1) + N * 5.0, L)
    roll = simulate_ring(drivers, L, speed0, spacing0, steps=1500)
    # vehicle 0 follows vehicle N-1
    torch.testing.assert_close(roll.rel_speed[:, 0], roll.speed[:, -1] - roll.speed[:, 0], rtol=0, atol=1e-12)
    # gaps + lengths = L at every step
    torch.testing.assert_close(roll.spacing.sum(1) + N * 5.0, L.unsqueeze(1).expand(B, 1500), rtol=0, atol=1e-8)
    # positions wrap: the gap of every vehicle is the position difference mod L minus the length
    x = roll.positions()
    assert (x[:, 0, -1] > L).all()  # they drove more than one lap
    ahead = torch.roll(x, 1, dims=1)
    gap = torch.remainder(ahead - x, L.view(B, 1, 1)) - 5.0
    torch.testing.assert_close(gap, roll.spacing, rtol=0, atol=1e-8)
    assert not roll.collided.any()


def test_ring_start_must_close():
    idm = every_kind()["idm"]
    drivers = Drivers.uniform(idm, 1, 3)
    with pytest.raises(ValueError, match="do not close the ring"):
        simulate_ring(drivers, 100.0, torch.full((1, 3), 5.0, dtype=torch.float64),
                      torch.full((1, 3), 10.0, dtype=torch.float64), steps=10)


def test_collisions_in_closed_loop():
    # Vehicle 2 (index 1) never brakes: it runs into vehicle 1, which stops behind a stopping leader;
    # vehicle 3 (an IDM) stays behind it. Per-vehicle flags and first steps, as in simulate.
    idm, zero = every_kind()["idm"], ZeroPolicy()
    T = 400
    lead = torch.cat([torch.full((1, 50), 10.0), torch.clamp(10.0 - 0.3 * torch.arange(1, T - 49), min=0.0).view(1, -1)],
                     dim=1).double()
    drivers = Drivers.per_vehicle([idm, zero, idm], 1)
    s0 = equilibrium_gap(idm, 10.0).item()
    roll = simulate_platoon(drivers, lead, torch.full((1, 3), 10.0, dtype=torch.float64),
                            torch.full((1, 3), s0, dtype=torch.float64))
    assert roll.collided.tolist() == [[False, True, False]]
    k = int(roll.collision_step[0, 1])
    assert roll.spacing[0, 1, k] <= 0 < roll.spacing[0, 1, k - 1]
    assert int(roll.collision_step[0, 0]) == -1
    # a masked (padded) step is never counted
    mask = torch.ones(1, T, dtype=torch.bool)
    mask[0, k:] = False
    again = simulate_platoon(drivers, lead, torch.full((1, 3), 10.0, dtype=torch.float64),
                             torch.full((1, 3), s0, dtype=torch.float64), mask=mask)
    assert not again.collided[0, 1]


def test_equilibrium_gap_of_idm():
    # IDM's equilibrium: s = (s0 + v T) / sqrt(1 - (v / v0)^beta)
    idm = every_kind()["idm"]
    v = torch.tensor([5.0, 10.0, 20.0], dtype=torch.float64)
    expected = (2.0 + v * 1.4) / torch.sqrt(1 - (v / 30.0) ** 4)
    torch.testing.assert_close(equilibrium_gap(idm, v), expected, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("kind", ["idm", "nna_rt", "ddpg_vrt", "rnn", "loess"])
def test_stacked_policies_of_one_kind_drive_as_they_do_alone(kind):
    # Three drivers of one kind (different weights), unequal numbers of vehicles: one stacked act
    # call a step, the same trajectories as one call per driver (bit for bit for elementwise kinds).
    make = {"idm": lambda k: IDMPolicy(torch.tensor([[30.0, 1.0 + 0.3 * k, 1.0 + 0.2 * k, 1.5, 4.0, 2.0]])),
            "nna_rt": lambda k: MLPPolicy(BatchedMLP(1, 30, 100, 1, generators([k])).requires_grad_(False), 10, 3.0),
            "ddpg_vrt": lambda k: DDPGPolicy(BatchedMLP(1, 30, 100, 1, generators([k])).requires_grad_(False), 10, 3.0),
            "rnn": lambda k: RNNPolicy(RNNNet(1, 20, generators([k])).requires_grad_(False), 3.0),
            "loess": lambda k: GridPolicy(torch.randn(1, 5, 7, 6, generator=torch.Generator().manual_seed(k)),
                                          torch.tensor([[-5.0, 0.0, 0.0]]), torch.tensor([[5.0, 80.0, 30.0]]))}[kind]
    pols = [make(k) for k in range(3)]
    index = torch.tensor([[0, 1, 0, 2, 0], [2, 2, 1, 0, 1]])
    stacked, alone = Drivers(pols, index), Drivers(pols, index, stack=False)
    assert len(stacked.groups()) == 1 and len(alone.groups()) == 3
    B, T = 2, 150
    lead = leaders.sinusoid(torch.tensor([9.0, 12.0]), T, amplitude=2.0, period=8.0, start=2.0)
    s0 = torch.full((B, 5), 15.0, dtype=torch.float64)
    a = simulate_platoon(stacked, lead, lead[:, :1].expand(B, 5).clone(), s0)
    b = simulate_platoon(alone, lead, lead[:, :1].expand(B, 5).clone(), s0)
    if kind in ("idm", "loess"):
        assert torch.equal(a.spacing, b.spacing)
    else:
        torch.testing.assert_close(a.spacing, b.spacing, rtol=0, atol=1e-4)
