"""Exploration noise: one Ornstein-Uhlenbeck process per agent (Section 4.5, NOTES item 6).

    x <- x + theta (mu - x) dt + sigma sqrt(dt) n,   n ~ N(0, 1)

The process lives on the actor's tanh output in [-1, 1] (as in Lillicrap et al., where these
theta and sigma come from), is added there, and the sum is clipped to [-1, 1] before the
scaling to m/s^2. It restarts at ``mu`` at every period start. The standard normals come from
the agent's own random stream (:mod:`.streams`), so an agent's noise does not depend on how many
agents share the batch.
"""

from __future__ import annotations

import math

import torch


class OUNoise:
    def __init__(self, n_agents: int, theta: float = 0.15, sigma: float = 0.2, dt: float = 1.0, mu: float = 0.0,
                 dtype=torch.float32, device=None):
        self.theta, self.sigma, self.dt, self.mu = float(theta), float(sigma), float(dt), float(mu)
        self.x = torch.full((n_agents,), self.mu, dtype=dtype, device=device)
        self._decay = 1.0 - self.theta * self.dt
        self._scale = self.sigma * math.sqrt(self.dt)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Restart the processes of the agents in ``mask`` (all when None) at ``mu``."""
        if mask is None:
            self.x.fill_(self.mu)
        else:
            self.x.masked_fill_(mask, self.mu)

    def step(self, normal: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
        """Advance the processes of the ``active`` agents with the draws ``normal`` (K,); returns x."""
        # x + theta (mu - x) dt = x (1 - theta dt) + theta mu dt
        new = torch.add(self.x * self._decay, normal, alpha=self._scale)
        if self.mu:
            new.add_(self.theta * self.mu * self.dt)
        if active is None:
            self.x = new
        else:
            self.x = torch.where(active, new, self.x)
        return self.x

    def state_dict(self) -> dict:
        return {"x": self.x.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.x = state["x"].to(device=self.x.device, dtype=self.x.dtype, copy=True)
