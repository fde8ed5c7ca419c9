"""Driving SUMO vehicles with any package policy (DDPG, NNa, RNN, Loess, IDM) through libsumo.

Each step, before ``simulationStep``: read every controlled vehicle's speed, its leader's speed
and the bumper-to-bumper gap (SUMO's ``getLeader`` gap plus the follower's ``minGap``, which
SUMO subtracts), push the state ``(speed, leader speed - speed, gap)`` into the vehicles'
reaction-time windows, evaluate the policy once for all of them (``act`` on ``(1, P, history, 3)``)
and command each vehicle's next speed ``max(0, v + a dt)`` (the first line of Eq. 3, from the
package's :func:`~carfollow.sim.simulator.kinematic_step`) with ``setSpeed``. Speed mode 0 turns
off SUMO's own safe-speed, acceleration and deceleration checks, so the commanded speed is the
speed; SUMO's ballistic update then moves the vehicle by the mean of the old and new speed,
which makes the gap follow Eq. 3's trapezoid exactly as in the package's simulator.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..sim.simulator import Policy, initial_history, kinematic_step, push_history


class PolicyController:
    """One policy for the SUMO vehicles ``vehicle_ids``, batched over them.

    A vehicle with no leader within ``lookahead`` metres sees a gap of ``lookahead`` and a leader at
    its own speed (a free road; learned policies were never trained on one, so keep leaders in
    range). The windows start as the first observed state repeated, as in the package's simulator.
    """

    def __init__(self, policy: Policy, vehicle_ids: Sequence[str], dt: float = 0.1, lookahead: float = 500.0,
                 dtype: torch.dtype = torch.float64):
        from .session import require_libsumo

        self.ls = require_libsumo()
        self.policy = policy
        self.ids = list(vehicle_ids)
        if not self.ids:
            raise ValueError("no vehicles to control")
        self.dt = float(dt)
        self.lookahead = float(lookahead)
        self.dtype = dtype
        known = set(self.ls.vehicle.getIDList())
        absent = [v for v in self.ids if v not in known]
        if absent:
            raise ValueError(f"vehicles {absent} are not in the simulation (not yet inserted, or arrived)")
        for v in self.ids:
            self.ls.vehicle.setSpeedMode(v, 0)
        self.min_gap = torch.tensor([self.ls.vehicle.getMinGap(v) for v in self.ids], dtype=dtype)
        self.window = None
        self.memory = None

    def observe(self) -> torch.Tensor:
        """The controlled vehicles' states ``(P, 3)``: speed, leader speed - speed, gap."""
        veh = self.ls.vehicle
        speed, leader_speed, gap = [], [], []
        for v in self.ids:
            s = veh.getSpeed(v)
            leader = veh.getLeader(v, self.lookahead)
            speed.append(s)
            if leader is None or not leader[0]:
                leader_speed.append(s)
                gap.append(self.lookahead)
            else:
                leader_speed.append(veh.getSpeed(leader[0]))
                gap.append(leader[1])
        speed = torch.tensor(speed, dtype=self.dtype)
        gap = torch.tensor(gap, dtype=self.dtype) + self.min_gap
        return torch.stack([speed, torch.tensor(leader_speed, dtype=self.dtype) - speed, gap], dim=-1)

    def step(self) -> torch.Tensor:
        """Observe, act, command the next speeds (call right before ``simulationStep``); the accelerations."""
        state = self.observe().unsqueeze(0)  # (1, P, 3)
        if self.window is None:
            self.window = initial_history(state, self.policy.history)
            self.memory = self.policy.initial_memory((1, len(self.ids)), state[..., 0])
        else:
            self.window = push_history(self.window, state)
        with torch.no_grad():
            acc, self.memory = self.policy.act(self.window, self.memory)
        acc = acc.to(self.dtype).reshape(1, -1)
        speed, rel, gap = state.unbind(-1)
        # Only the speed is used: SUMO integrates the positions (its ballistic update = Eq. 3's gap).
        speed_next = kinematic_step(speed, rel, gap, speed, acc, self.dt)[0].reshape(-1).tolist()
        for v, s in zip(self.ids, speed_next):
            self.ls.vehicle.setSpeed(v, s)
        return acc.reshape(-1)
