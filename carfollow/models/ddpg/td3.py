"""The TD3 update (Fujimoto, van Hoof & Meger 2018, Algorithm 1) for K agents at once, in the
style of :mod:`.agent`: one parameter table ``[actor | critic | critic2]``
(:class:`~.networks.TwinLayout`), hand-written gradients, masked Adam, in-place Polyak.

One update per agent, on a minibatch from its own memory:

* target: ``y = r + gamma (1 - terminated) min(Q1', Q2')(s', a')`` with the smoothed target action
  ``a' = clip(mu'(s') + clip(policy_noise * n, -noise_clip, noise_clip), -1, 1)``, ``n ~ N(0, 1)``
  one per transition from the agent's own stream (:mod:`.streams`, purpose ``smoothing``);
* both critics: minimise ``mean w (Q_i(s, a) - y)^2`` (``w = 1`` unless importance weights are given);
* on every ``policy_delay``-th update of the agent (its critics' step count divisible by it): the
  actor ascends ``mean Q1(s, mu(s))`` through the freshly updated first critic, and every target
  network (actor, both critics) moves by Polyak.

The actor's Adam has its own clock (step count and bias correction), ticked on the delayed steps
only; both critics share one Adam over their columns, ticked on every update. An agent outside
the update's mask moves in nothing: weights, targets, moments, clocks and its random stream.
"""

from __future__ import annotations

import torch

from .agent import (
    AdamClock,
    BatchedAdam,
    _leaves,
    _rows,
    actor_grads,
    copy_tables,
    critic_grads,
    policy_action,
    polyak_,
    q_value,
)
from .buffer import Columns
from .networks import TwinLayout
from .streams import BlockStream, StreamRows


class TD3Learner:
    """Online and target networks (actor and twin critics), their optimisers, and TD3's update.
    ``smoothing`` is the agents' stream of standard normals, ``(K, N)`` per update (a
    :class:`BlockStream` of :func:`~.streams.normal_draw`, or a :class:`StreamRows` of one)."""

    def __init__(self, layout: TwinLayout, columns: Columns, params: torch.Tensor, gamma: float, tau: float,
                 actor_lr: float, critic_lr: float, beta1: float = 0.9, beta2: float = 0.999, eps: float = 1e-8,
                 critic_weight_decay: float = 0.0, *, policy_noise: float, noise_clip: float, policy_delay: int,
                 smoothing: BlockStream | StreamRows):
        if not isinstance(layout, TwinLayout):
            raise TypeError(f"TD3 needs a TwinLayout (two critics), got {type(layout).__name__}")
        K = params.shape[0]
        dev = params.device
        self.layout, self.columns = layout, columns
        self.gamma, self.tau = float(gamma), float(tau)
        self.policy_noise, self.noise_clip, self.policy_delay = float(policy_noise), float(noise_clip), int(policy_delay)
        self.smoothing = smoothing
        self.params = params
        self.targets = params.clone()
        # the critics step on every update, the actor on every policy_delay-th: two clocks
        self.clock = AdamClock(K, beta1, beta2, params.dtype, dev)
        self.actor_clock = AdamClock(K, beta1, beta2, params.dtype, dev)
        self.actor_opt = BatchedAdam(K, layout.actor.numel, actor_lr, eps=eps, dtype=params.dtype,
                                     clock=self.actor_clock, device=dev)
        self.critic_opt = BatchedAdam(K, 2 * layout.critic.numel, critic_lr, eps=eps, dtype=params.dtype,
                                      clock=self.clock, weight_decay=critic_weight_decay, device=dev)
        self.nets = layout.views(self.params)
        self.target_nets = layout.views(self.targets)
        self._actor_params = self.params[:, layout.actor_cols]
        self._critic_params = self.params[:, layout.critic_cols]  # both critics
        c = columns
        self._cols = (c.actor_input, c.critic_state, c.critic_input, slice(c.reward, c.reward + 1),
                      slice(c.terminated, c.terminated + 1), c.next_actor_input, c.next_critic_state)
        # per agent, summed: critic 1's loss and Q(s, a) over updates, -Q1(s, mu(s)) over actor updates
        self.stats = torch.zeros(K, 3, dtype=params.dtype, device=dev)
        self._steps_at_take = torch.zeros(K, dtype=torch.long, device=dev)
        self._actor_steps_at_take = torch.zeros(K, dtype=torch.long, device=dev)
        self._mask = None

    @property
    def steps(self) -> torch.Tensor:
        """Updates per agent (its critics' step count)."""
        return self.clock.steps

    def td_target(self, rows: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        """The clipped double-Q target ``y`` (K, 1, N) for feature-major transitions ``rows``
        (K, width, N), with the smoothing noise's standard normals ``normal`` (K, N)."""
        _, _, _, reward, terminated, next_actor_input, next_critic_state = self._cols
        t = self.target_nets
        with torch.no_grad():
            noise = normal.unsqueeze(1).mul(self.policy_noise).clamp_(-self.noise_clip, self.noise_clip)
            a = policy_action(t.actor, rows[:, next_actor_input]).add_(noise).clamp_(-1.0, 1.0)
            x = torch.cat([rows[:, next_critic_state], a], dim=1)
            q = torch.minimum(q_value(t.critic, x), q_value(t.critic2, x))
            return torch.addcmul(rows[:, reward], 1.0 - rows[:, terminated], q, value=self.gamma)

    def update(self, batch: torch.Tensor, mask: torch.Tensor, weights: torch.Tensor | None = None,
               return_td: bool = False) -> torch.Tensor | None:
        """One update of every agent in ``mask`` on its minibatch ``batch`` (K, N, width), as
        :meth:`ReplayBuffer.sample` returns it; ``weights`` (K, N): importance weights of the
        critics' losses (prioritized replay). With ``return_td``, returns ``|Q1(s, a) - y|`` (K, N)
        from before the update.

        Pass the same ``mask`` object while the set of learning agents is unchanged: tensors
        derived from it are cached.
        """
        actor_input, critic_state, critic_input = self._cols[:3]
        if mask is not self._mask:
            self._mask = mask
            self._mask_long = mask.to(torch.long)
            self._mask_w = mask.to(self.params.dtype).unsqueeze(1)
        with torch.no_grad():
            rows = batch.transpose(1, 2).contiguous()
            y = self.td_target(rows, self.smoothing.take(self._mask_long))
            w = None if weights is None else weights.unsqueeze(1)
            x = rows[:, critic_input]
            q, diff, g1 = critic_grads(self.nets.critic, x, y, w)
            _, _, g2 = critic_grads(self.nets.critic2, x, y, w)
            self.critic_opt.step(self._critic_params, torch.cat([g1, g2], dim=1), mask, self.clock.tick(mask))
            delayed = (self.clock.steps.remainder(self.policy_delay) == 0) & mask
            loss = diff.square() if w is None else diff.square().mul_(w)  # the loss critic 1 minimises
            stats = torch.cat([loss.mean(2), q.mean(2)], dim=1)
            self.stats[:, :2].addcmul_(stats, self._mask_w)
            if bool(delayed.any()):
                q_pi, g_actor = actor_grads(self.nets.actor, self.nets.critic, rows[:, actor_input],
                                            rows[:, critic_state])
                self.actor_opt.step(self._actor_params, g_actor, delayed)
                d = delayed.to(self.params.dtype).unsqueeze(1)
                polyak_(self.targets, self.params, d * self.tau)  # on the delayed agents only
                self.stats[:, 2:].addcmul_(q_pi.view(-1, 1), d, value=-1.0)  # the actor loss is -Q1
            return diff.abs().squeeze(1) if return_td else None

    def subset(self, agents: torch.Tensor) -> TD3Learner:
        """A learner for the agents ``agents`` (indices) alone, with copies of their rows of every
        table and a view of their rows of the smoothing stream (:class:`StreamRows`);
        :meth:`absorb` writes the tables back."""
        a, c = self.actor_opt, self.critic_opt
        parent = self.smoothing.parent if isinstance(self.smoothing, StreamRows) else self.smoothing
        rows = agents if not isinstance(self.smoothing, StreamRows) else self.smoothing.agents.index_select(0, agents)
        part = TD3Learner(self.layout, self.columns, self.params.index_select(0, agents), self.gamma, self.tau,
                          a.lr, c.lr, self.clock.beta1, self.clock.beta2, a.eps, c.weight_decay,
                          policy_noise=self.policy_noise, noise_clip=self.noise_clip, policy_delay=self.policy_delay,
                          smoothing=StreamRows(parent, rows))
        part.load_tables({key: _rows(val, agents) for key, val in self.tables().items()})
        return part

    def absorb(self, part: TD3Learner, agents: torch.Tensor) -> None:
        """Write back the rows of a :meth:`subset` learner for ``agents``."""
        for mine, theirs in zip(_leaves(self.tables()), _leaves(part.tables()), strict=True):
            mine.index_copy_(0, agents, theirs)

    def copy_actors(self, part: TD3Learner, agents: torch.Tensor) -> None:
        """Only the online actors of a :meth:`subset` learner, so that its agents act on their
        current weights."""
        cols = self.layout.actor_cols
        self.params[:, cols].index_copy_(0, agents, part.params[:, cols])

    def take_stats(self) -> dict[str, torch.Tensor]:
        """Per-agent means since the last call: critic_loss and q_mean (critic 1's) per update,
        actor_loss per actor update, and the update count."""
        s = self.stats
        updates = self.clock.steps - self._steps_at_take
        actor_updates = self.actor_clock.steps - self._actor_steps_at_take
        n, na = updates.clamp_min(1).to(s.dtype), actor_updates.clamp_min(1).to(s.dtype)
        out = {"critic_loss": s[:, 0] / n, "q_mean": s[:, 1] / n, "actor_loss": s[:, 2] / na, "updates": updates,
               "actor_updates": actor_updates}
        self.stats = torch.zeros_like(s)
        self._steps_at_take = self.clock.steps.clone()
        self._actor_steps_at_take = self.actor_clock.steps.clone()
        return out

    def tables(self) -> dict:
        """Every per-agent table (rows = agents): what :meth:`subset` copies and :meth:`absorb` writes back."""
        return {"params": self.params, "targets": self.targets, "clock": self.clock.state_dict(),
                "actor_clock": self.actor_clock.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "stats": self.stats,
                "steps_at_take": self._steps_at_take, "actor_steps_at_take": self._actor_steps_at_take}

    def load_tables(self, state: dict) -> None:
        copy_tables(self.tables(), state)

    def state_dict(self) -> dict:
        """The tables and the smoothing stream's state (a whole learner's: a subset's stream is its parent's)."""
        if isinstance(self.smoothing, StreamRows):
            raise TypeError("a subset learner's smoothing stream belongs to its parent: save the parent")
        return {**self.tables(), "smoothing": self.smoothing.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if "actor_clock" not in state:
            raise ValueError("not a TD3 learner's state (no actor_clock): saved by algorithm=ddpg?")
        self.load_tables(state)
        self.smoothing.load_state_dict(state["smoothing"])
