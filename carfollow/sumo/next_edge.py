"""Why SUMO's IDM ring parts from the package's ring when waves form: SUMO's next-edge leaders.

SUMO plans each vehicle's speed against the leader on its own lane *and* against the rearmost
vehicle of every lane ahead that its look-ahead reaches (``MSVehicle::planMoveInternal``: the loop
over the lanes ahead stops only after more than five vehicle lengths of further lanes have been
seen, so the next edge is always looked at), and it takes the smallest of those speeds. For the
Krauss model the nearest leader always gives the smallest; for the IDM a slower vehicle further
ahead can give a smaller one, since its desired gap grows with the speed difference. So on the
ring of :func:`~carfollow.sumo.network.ring_road`, while a vehicle and its leader are on one edge
and the rearmost vehicle of the next edge (the car two or more ahead) is much slower, SUMO brakes
for that car. In calm traffic that never binds; in stop-and-go waves it does.

:func:`ring_with_next_edge_leaders` is the package's ring (the IDM's Eq. 1-2 through
:class:`~carfollow.models.idm.IDMPolicy`, Eq. 3 through ``kinematic_step``) with that one rule
added, and SUMO's zeroing of creeping speeds: it reproduces SUMO's trajectories to rounding
(docs/sumo.md). :func:`ring_agreement` measures both the plain package ring and this one against
a :func:`~carfollow.sumo.ring.sumo_ring_idm` run.
"""

from __future__ import annotations

import numpy as np
import torch

from ..models.idm_law import PARAM_NAMES, IDMPolicy
from ..sim.chain import Drivers, simulate_ring
from ..sim.simulator import advance_speed
from .network import RING_EDGES
from .vtypes import params_dict

#: SUMO sets a new speed below this to 0 at dt = 0.1 s (``NUMERICAL_EPS_SPEED = 0.1 NUMERICAL_EPS dt``).
CREEP_SPEED = 1e-5


def _idm(params: dict) -> IDMPolicy:
    p = params_dict({k: params[k] for k in PARAM_NAMES})
    return IDMPolicy(torch.tensor([[p[k] for k in PARAM_NAMES]], dtype=torch.float64),
                     min_spacing=0.001, max_deceleration=float(params.get("max_deceleration", 9.0)))


def ring_with_next_edge_leaders(params: dict, speed0: np.ndarray, position0: np.ndarray, steps: int,
                                length_m: float, dt: float = 0.1, vehicle_length: float = 5.0,
                                n_edges: int = len(RING_EDGES)) -> dict:
    """The package's IDM ring with SUMO's next-edge leaders (module docstring).

    ``position0`` are unwrapped front-bumper positions (vehicle i behind i - 1, vehicle 0 behind
    n - 1), the circle cut into ``n_edges`` equal edges from position 0. Returns ``speed``,
    ``position``, ``gap`` ``(steps + 1, n)`` and ``binding``, the number of (step, vehicle) pairs
    where the next edge's rearmost vehicle gave the lower acceleration.
    """
    policy = _idm(params)
    edge_len = length_m / n_edges
    v = torch.as_tensor(np.asarray(speed0, dtype=float)).reshape(1, -1)
    x = torch.as_tensor(np.asarray(position0, dtype=float)).reshape(-1)
    n = v.shape[1]
    speeds, positions, binding = [v[0].clone()], [x.clone()], 0
    leader = torch.roll(torch.arange(n), 1)
    for _ in range(steps):
        ahead = torch.roll(x, 1)
        ahead[0] += length_m
        gap = (ahead - x - vehicle_length).reshape(1, n)
        v_lead = torch.roll(v, 1, dims=1)
        acc, _ = policy.act(torch.stack([v, v_lead - v, gap], dim=-1).unsqueeze(-2), None)
        pos = torch.remainder(x, length_m)
        edge = torch.div(pos, edge_len, rounding_mode="floor").long().clamp(max=n_edges - 1)
        lane_pos = pos - edge * edge_len
        # the rearmost vehicle of each edge (inf: an empty edge), then each vehicle's next edge's
        on_edge = edge.unsqueeze(0) == torch.arange(n_edges).unsqueeze(1)  # (E, n)
        rear_pos, rear = torch.where(on_edge, lane_pos, torch.full_like(lane_pos, float("inf"))).min(dim=1)
        nxt = (edge + 1) % n_edges
        r = rear[nxt]
        applies = (edge[leader] == edge) & (lane_pos[leader] > lane_pos) & torch.isfinite(rear_pos[nxt])
        if bool(applies.any()):
            far_gap = (edge_len - lane_pos) + lane_pos[r] - vehicle_length
            far = torch.stack([v[0], v[0, r] - v[0], far_gap], dim=-1).reshape(1, n, 1, 3)
            a_far = policy.act(far, None)[0]
            lower = applies.unsqueeze(0) & (a_far < acc)
            binding += int(lower.sum())
            acc = torch.where(lower, a_far, acc)
        v_next = advance_speed(v, acc, dt)  # the gap follows from the positions below
        v_next = torch.where(v_next < CREEP_SPEED, torch.zeros_like(v_next), v_next)
        x = x + 0.5 * (v[0] + v_next[0]) * dt  # SUMO's ballistic position update (Eq. 3's trapezoid)
        v = v_next
        speeds.append(v[0].clone())
        positions.append(x.clone())
    position = torch.stack(positions).numpy()
    ahead = np.roll(position, 1, axis=1)
    ahead[:, 0] += length_m
    return {"speed": torch.stack(speeds).numpy(), "position": position, "gap": ahead - position - vehicle_length,
            "binding": binding}


def ring_agreement(sumo: dict, params: dict, length_m: float, dt: float = 0.1, tolerance: float = 1e-9) -> dict:
    """A :func:`~carfollow.sumo.ring.sumo_ring_idm` run against the package's ring
    (:func:`~carfollow.sim.chain.simulate_ring`, from SUMO's state at t = 0) and against
    :func:`ring_with_next_edge_leaders`. Per comparison: the largest position, gap and speed
    differences, and the first time the position difference exceeds ``tolerance`` (None if never)."""
    steps = sumo["speed"].shape[0] - 1
    n = sumo["speed"].shape[1]
    length = float(sumo.get("length", 5.0))
    speed0 = torch.as_tensor(sumo["speed"][0]).reshape(1, n)
    gap0 = torch.as_tensor(sumo["gap"][0]).reshape(1, n)
    roll = simulate_ring(Drivers.uniform(_idm(params), 1, n), length_m, speed0, gap0, steps + 1, length, dt)
    package = {"speed": roll.speed[0].numpy().T, "gap": roll.spacing[0].numpy().T,
               "position": roll.positions()[0].numpy().T + sumo["position"][0, 0]}
    rule = ring_with_next_edge_leaders(params, sumo["speed"][0], sumo["position"][0], steps, length_m, dt, length)
    out = {}
    for name, r in (("package", package), ("next_edge_leaders", rule)):
        dx = np.abs(r["position"] - sumo["position"]).max(axis=1)
        over = np.nonzero(dx > tolerance)[0]
        out[name] = {"position": float(dx.max()), "gap": float(np.abs(r["gap"] - sumo["gap"]).max()),
                     "speed": float(np.abs(r["speed"] - sumo["speed"]).max()),
                     "first_time": float(over[0] * dt) if len(over) else None}
    out["next_edge_leaders"]["binding"] = rule["binding"]
    out["speed_std"] = float(sumo["speed"][-600:].std())
    return out
