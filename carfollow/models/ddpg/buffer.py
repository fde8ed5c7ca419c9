"""Replay memory of K agents: K ring buffers in one preallocated table.

A transition is one row ``[1 | s | extra | a | r | terminated | truncated | 1 | s' | extra']``:
``s`` the scaled, flattened state window, ``extra`` the earlier actions the critic may see
(zero width by default), ``a`` the action in the actor's [-1, 1] units. The constant 1 columns
let a minibatch slice feed the networks' bias-augmented hidden layers directly (see
:mod:`.networks`). ``terminated`` marks a collision (the period ends in a true terminal state:
no bootstrap); ``truncated`` marks the end of a recorded period (the world goes on: the target
bootstraps from ``s'``), NOTES items 4-5.

The table has ``capacity + 1`` rows per agent: the last is a scratch row that idle agents write
to, so that a lockstep step can write every agent's row with one indexed assignment without
touching the memory of agents that did not act.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Columns:
    """Column positions in a transition row."""

    n_state: int
    n_extra: int

    @property
    def width(self) -> int:
        return 2 * (1 + self.n_state + self.n_extra) + 4

    @property
    def state(self) -> slice:
        return slice(1, 1 + self.n_state)

    @property
    def actor_input(self) -> slice:
        """``[1 | s]``."""
        return slice(0, 1 + self.n_state)

    @property
    def critic_state(self) -> slice:
        """``[1 | s | extra]``: the critic's input without the action."""
        return slice(0, 1 + self.n_state + self.n_extra)

    @property
    def critic_input(self) -> slice:
        """``[1 | s | extra | a]``: exactly what the critic reads for Q(s, a)."""
        return slice(0, 2 + self.n_state + self.n_extra)

    @property
    def action(self) -> int:
        return 1 + self.n_state + self.n_extra

    @property
    def reward(self) -> int:
        return self.action + 1

    @property
    def terminated(self) -> int:
        return self.action + 2

    @property
    def truncated(self) -> int:
        return self.action + 3

    @property
    def next_state(self) -> slice:
        return slice(self.action + 5, self.action + 5 + self.n_state)

    @property
    def next_actor_input(self) -> slice:
        return slice(self.action + 4, self.action + 5 + self.n_state)

    @property
    def next_critic_state(self) -> slice:
        return slice(self.action + 4, self.action + 5 + self.n_state + self.n_extra)


class ReplayBuffer:
    def __init__(self, n_agents: int, capacity: int, columns: Columns, dtype=torch.float32, device=None):
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.columns = columns
        self.table = torch.zeros(n_agents, capacity + 1, columns.width, dtype=dtype, device=device)
        self.pos = torch.zeros(n_agents, dtype=torch.long, device=device)
        self.size = torch.zeros(n_agents, dtype=torch.long, device=device)
        self._agents = torch.arange(n_agents, device=device)
        self._full = False  # every agent's ring is full: sizes stop changing
        self._ones = torch.ones(n_agents, 1, dtype=dtype, device=device)
        self._flat = self.table.view(n_agents * (capacity + 1), columns.width)
        self._offsets = (self._agents * (capacity + 1)).unsqueeze(1)

    @property
    def n_agents(self) -> int:
        return self.table.shape[0]

    def pack(self, state, extra, action, reward, terminated, truncated, next_state, next_extra) -> torch.Tensor:
        """One row per agent ``(K, width)`` from per-agent pieces (vectors are ``(K,)``)."""
        dt = state.dtype
        scalars = torch.stack([action, reward, terminated.to(dt), truncated.to(dt)], dim=1)
        one = self._ones[:state.shape[0]]
        return torch.cat([one, state, extra, scalars, one, next_state, next_extra], dim=1)

    def add(self, rows: torch.Tensor, active: torch.Tensor, active_long: torch.Tensor | None = None) -> None:
        """Store ``rows[k]`` in agent k's ring where ``active[k]``; the oldest row goes when full.
        ``active_long`` is ``active`` as integers, when the caller has it already."""
        step = active.to(torch.long) if active_long is None else active_long
        self._flat.index_copy_(0, torch.where(active, self.pos, self.capacity).add_(self._offsets[:, 0]), rows)
        self.pos.add_(step).remainder_(self.capacity)
        if not self._full:
            self.size.add_(step).clamp_(max=self.capacity)
            self._full = bool((self.size == self.capacity).all())

    def sample(self, uniforms: torch.Tensor, agents: torch.Tensor | None = None) -> torch.Tensor:
        """Rows drawn uniformly with replacement from each agent's filled part: ``uniforms`` (K, N)
        in [0, 1) (from the agent's own stream) -> transitions (K, N, width). Agents with an empty
        memory get scratch rows (callers mask them out). With ``agents`` (indices), only theirs:
        ``uniforms[agents]`` -> (len(agents), N, width)."""
        size, offsets = self.size.unsqueeze(1), self._offsets
        if agents is not None:
            uniforms, size, offsets = uniforms.index_select(0, agents), size[agents], offsets[agents]
        idx = torch.minimum((uniforms * size).long(), (size - 1).clamp_min(0)).add_(offsets)
        return self._flat.index_select(0, idx.view(-1)).view(*idx.shape, self.columns.width)

    def clear(self) -> None:
        """Forget every transition (the paper's adaptivity retraining starts so)."""
        self.table.zero_()
        self.pos.zero_()
        self.size.zero_()
        self._full = False

    def state_dict(self) -> dict:
        return {"table": self.table, "pos": self.pos, "size": self.size, "capacity": self.capacity}

    def load_state_dict(self, state: dict) -> None:
        if tuple(state["table"].shape) != tuple(self.table.shape):
            raise ValueError(f"replay table shape {tuple(state['table'].shape)} does not match "
                             f"{tuple(self.table.shape)} (different config?)")
        self.table.copy_(state["table"])
        self.pos.copy_(state["pos"])
        self.size.copy_(state["size"])
        self._full = bool((self.size == self.capacity).all())
