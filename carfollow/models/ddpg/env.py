"""The training environment: K followers, each replaying its own driver's periods, in lockstep.

Section 4.1: the leader's speed is replayed from data, the follower starts every period from its
observed speed and spacing, and the agent's acceleration moves it through
:func:`carfollow.sim.simulator.kinematic_step` (Eq. 3, speed clamped at 0); the reaction-time
window is built with ``initial_history`` / ``push_history``, exactly as in evaluation.

An episode is the agent's list of periods simulated one after the other. Each agent's episode
is laid out as one flat trace (its periods concatenated) with, at every sample, what the step
*into* that sample needs: the leader's and the observed follower's values, whether the sample
ends its period, and where and in which state the next period starts. A lockstep step is then
one gather per agent plus a few whole-batch operations, whatever the period boundaries.

Reward (NOTES items 1 and 7), on the state after the action:
``r = -log(|x_sim - x_obs| / max(x_obs, floor) + eps)``, x = speed (DDPGv) or spacing (DDPGs).
A spacing <= 0 ends the period as a *termination* with ``collision_penalty`` added; the end of a
recorded period is a *truncation* (NOTES items 4-5).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from ...data.dataset import DT, Period
from ...sim.simulator import initial_history, kinematic_step, push_history
from ..nets import scale_states

# channels of the flat episode trace: the leader's speed, the observed value of the reward's
# quantity (speed or spacing) and 1 / max(that, floor), whether the sample ends its period, and the
# observed initial state of the period after it
V_LEADER, X_OBS, INV_DEN, IS_LAST, V0_NEXT, DV0_NEXT, S0_NEXT = range(7)
N_CHANNELS = 7


class Step(NamedTuple):
    reward: torch.Tensor  # (K,)
    terminated: torch.Tensor  # (K,) bool: collision (False for idle agents)
    truncated: torch.Tensor  # (K,) bool: end of a recorded period (False for idle agents)
    next_state: torch.Tensor  # (K, 3 * history), scaled: s' of the transition (terminal state included)
    next_extra: torch.Tensor  # (K, n_extra): earlier actions as seen from s'
    period_start: torch.Tensor  # (K,) bool: the agent starts a new period at the next step
    any_period_start: bool  # period_start.any(): the active set may have changed


class ReplayEnv:
    def __init__(self, periods: Sequence[Sequence[Period]], reward: str = "speed", history: int = 1,
                 n_extra: int = 0, reward_eps: float = 1e-2, reward_floor: float = 1.0,
                 collision_penalty: float = -10.0, max_acc: float = 3.0, dt: float = DT, dtype=torch.float32,
                 device=None):
        if reward not in ("speed", "spacing"):
            raise ValueError(f"reward must be 'speed' or 'spacing', got {reward!r}")
        self.periods = [list(g) for g in periods]
        for k, g in enumerate(self.periods):
            if not any(len(p) >= 2 for p in g):
                raise ValueError(f"agent {k}: no period with at least 2 samples to train on")
        self.K = len(self.periods)
        self.reward_kind = reward
        self.history = int(history)
        self.n_extra = int(n_extra)
        self.eps, self.floor, self.penalty = float(reward_eps), float(reward_floor), float(collision_penalty)
        self.max_acc = float(max_acc)
        self.dt = float(dt)
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._agents = torch.arange(self.K, device=self.device)
        self.active = torch.zeros(self.K, dtype=torch.bool, device=self.device)

    @property
    def n_state(self) -> int:
        return 3 * self.history

    def start_episode(self, orders: Sequence[Sequence[int]] | None = None) -> None:
        """Lay out each agent's periods (in ``orders[k]``, default data order) and start at the first."""
        orders = orders or [range(len(g)) for g in self.periods]
        traces = [_trace([self.periods[k][i] for i in orders[k]], self.reward_kind, self.floor)
                  for k in range(self.K)]
        self.lengths = torch.tensor([len(tr) for tr, _, _ in traces], dtype=torch.long, device=self.device)
        # steps each agent takes in the episode unless a collision ends a period early: len - 1 a period
        # (progress logging only: kept on the CPU)
        self.planned_steps = torch.tensor([len(tr) - int(tr[:, IS_LAST].sum()) for tr, _, _ in traces], dtype=torch.long)
        L = int(self.lengths.max()) + 1  # idle agents read (harmlessly) one padding sample
        data = np.zeros((self.K, L, N_CHANNELS))
        next_start = np.zeros((self.K, L), dtype=np.int64)
        first = np.zeros((self.K, 3))
        for k, (tr, ns, init) in enumerate(traces):
            n = len(tr)
            data[k, :n] = tr
            data[k, n:] = (10.0, 10.0, 0.1, 0.0, 10.0, 0.0, 10.0)
            next_start[k, :n] = ns
            next_start[k, n:] = n
            first[k] = init
        # laid out on the CPU (numpy), then one copy each to the device
        self.data = torch.as_tensor(data, dtype=self.dtype, device=self.device)
        self.next_start = torch.as_tensor(next_start, device=self.device)
        raw = torch.as_tensor(first, dtype=self.dtype, device=self.device)
        self.pos = torch.zeros(self.K, dtype=torch.long, device=self.device)
        self.speed, self.rel_speed, self.spacing = raw.unbind(1)
        self.window = initial_history(scale_states(raw), self.history)
        self.extra = torch.zeros(self.K, self.n_extra, dtype=self.dtype, device=self.device)
        self._set_active(self.lengths > 1)

    def _set_active(self, active: torch.Tensor) -> None:
        self.active = active
        self._active_long = active.to(torch.long)

    @property
    def state(self) -> torch.Tensor:
        """The current scaled state window, flattened: ``(K, 3 * history)``, oldest first."""
        return self.window.flatten(1)

    def step(self, action: torch.Tensor) -> Step:
        """Move every active follower by ``action`` (K,) in [-1, 1] (times ``max_acc`` m/s^2) for
        one step. Idle agents stay at their position in the trace; their results are garbage
        (finite) and flagged neither terminated nor truncated."""
        act = self.active
        nxt = self.pos + self._active_long
        row = self.data[self._agents, nxt]
        v2, dv2, s2 = kinematic_step(self.speed, self.rel_speed, self.spacing, row[:, V_LEADER],
                                     action * self.max_acc, self.dt)
        sim = v2 if self.reward_kind == "speed" else s2
        reward = (sim - row[:, X_OBS]).abs_().mul_(row[:, INV_DEN]).add_(self.eps).log_().neg_()
        terminated = (s2 <= 0) & act
        if self.penalty:
            reward.add_(terminated, alpha=self.penalty)
        last = row[:, IS_LAST] > 0  # never on an idle agent's padding sample
        reset = terminated | last
        window2 = push_history(self.window, scale_states(torch.stack([v2, dv2, s2], dim=1)))
        extra2 = torch.cat([self.extra[:, 1:], action.unsqueeze(1)], dim=1) if self.n_extra else self.extra
        any_reset = bool(reset.any())
        if not any_reset:
            self.pos = nxt
            self.speed, self.rel_speed, self.spacing = v2, dv2, s2
            self.window, self.extra = window2, extra2
            return Step(reward, terminated, last, window2.flatten(1), extra2, reset, False)
        # someone's period ends: it restarts from the next period's observed initial state
        truncated = last & ~terminated
        r1 = reset.unsqueeze(1)
        init = row[:, V0_NEXT:S0_NEXT + 1]
        self.pos = torch.where(reset, self.next_start[self._agents, nxt], nxt)
        raw = torch.where(r1, init, torch.stack([v2, dv2, s2], dim=1))
        self.speed, self.rel_speed, self.spacing = raw.unbind(1)
        self.window = torch.where(r1.unsqueeze(2), initial_history(scale_states(init), self.history), window2)
        if self.n_extra:
            self.extra = extra2.masked_fill(r1, 0.0)
        self._set_active(act & (self.pos < self.lengths))
        return Step(reward, terminated, truncated, window2.flatten(1), extra2, reset, True)


def _trace(periods: Sequence[Period], reward: str, floor: float):
    """Concatenate periods into ``(L, N_CHANNELS)``, the index of the next period's start at every
    sample, and the first period's observed initial state ``(v, dv, S)``."""
    periods = [p for p in periods if len(p) >= 2]
    starts = np.cumsum([0] + [len(p) for p in periods])
    L = int(starts[-1])
    out = np.zeros((L, N_CHANNELS))
    next_start = np.zeros(L, dtype=np.int64)

    def initial(p: Period):
        return (p.v_follower[0], p.v_leader[0] - p.v_follower[0], p.spacing[0])

    for i, p in enumerate(periods):
        a, b = starts[i], starts[i + 1]
        x = p.v_follower if reward == "speed" else p.spacing
        out[a:b, V_LEADER] = p.v_leader
        out[a:b, X_OBS] = x
        out[a:b, INV_DEN] = 1.0 / np.maximum(x, floor)
        out[b - 1, IS_LAST] = 1.0
        out[a:b, V0_NEXT:S0_NEXT + 1] = initial(periods[i + 1] if i + 1 < len(periods) else p)
        next_start[a:b] = b
    return out, next_start, initial(periods[0])
