"""The one car-following simulator: the paper's Eq. 3 kinematics, batched.

Every model in the package (DDPG agents, IDM, NNa, RNN, Loess) is a :class:`Policy` that this
module rolls out; none of them integrates the kinematics itself. The leader's speed is replayed
from data, the follower starts from its observed speed and spacing, and at every 0.1 s step the
policy's acceleration moves the follower:

    v(t+1)  = max(0, v(t) + a(t) dt)
    dv(t+1) = v_leader(t+1) - v(t+1)
    S(t+1)  = S(t) + (dv(t) + dv(t+1)) / 2 * dt

Tensors carry two batch dimensions, ``(M, P)``: M independent models (a GA population, K DDPG
agents) times P periods. Data may be shared by all models (``(P, T)``) or given per model
(``(M, P, T)``). The loop is over time only; everything else is one tensor operation, so the
same code runs on CPU or GPU and gradients can flow through it (the RNN baseline trains so).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from ..data.dataset import DT, PeriodBatch

#: Order of the state features every policy receives.
STATE_FEATURES = ("speed", "rel_speed", "spacing")


@runtime_checkable
class Policy(Protocol):
    """A car-following model as the simulator sees it.

    ``history`` is how many past states the policy reads (1: the current state only; 10: the
    last second, for reaction-time models). ``act`` receives ``states`` of shape
    ``(M, P, history, 3)``, oldest first, features ``(speed, rel_speed, spacing)`` in SI units,
    and its ``memory`` (``None`` for memoryless policies), and returns the accelerations
    ``(M, P)`` in m/s^2 and the new memory.

    Optional: ``models_innermost = True`` asks the simulator to store states with the models as
    the innermost dimension (faster for elementwise policies with per-model parameters; the
    values are the same, see ``_simulate_preallocated``).
    """

    history: int

    def initial_memory(self, batch_shape: tuple[int, int], like: torch.Tensor) -> Any: ...

    def act(self, states: torch.Tensor, memory: Any) -> tuple[torch.Tensor, Any]: ...


def kinematic_step(speed: torch.Tensor, rel_speed: torch.Tensor, spacing: torch.Tensor,
                   leader_next: torch.Tensor, acceleration: torch.Tensor, dt: float = DT, out=None):
    """One step of Eq. 3 with the speed clamped at zero (NOTES item 4). Returns the next state.

    ``out``: three tensors (speed, rel_speed, spacing) to write the next state into instead of
    allocating it (same operations in the same order, so the same values; not differentiable).

    The step is its two halves, :func:`advance_speed` then :func:`advance_gap`: a closed loop
    (:mod:`carfollow.sim.chain`) calls them apart, since there a vehicle's next leader speed is
    the next speed of the vehicle ahead, known only once every speed has advanced.
    """
    if out is None:
        speed_next = advance_speed(speed, acceleration, dt)
        return (speed_next, *advance_gap(rel_speed, spacing, leader_next, speed_next, dt))
    speed_next, rel_next, spacing_next = out
    advance_speed(speed, acceleration, dt, out=speed_next)
    advance_gap(rel_speed, spacing, leader_next, speed_next, dt, out=(rel_next, spacing_next))
    return speed_next, rel_next, spacing_next


def advance_speed(speed: torch.Tensor, acceleration: torch.Tensor, dt: float = DT, out=None) -> torch.Tensor:
    """Eq. 3's first line: ``v(t+1) = max(0, v(t) + a(t) dt)`` (into ``out`` when given)."""
    if out is None:
        return torch.clamp(speed + acceleration * dt, min=0.0)
    return torch.mul(acceleration, dt, out=out).add_(speed).clamp_min_(0.0)


def advance_gap(rel_speed: torch.Tensor, spacing: torch.Tensor, leader_next: torch.Tensor,
                speed_next: torch.Tensor, dt: float = DT, out=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 3's second and third lines: ``dv(t+1) = v_leader(t+1) - v(t+1)`` and the trapezoid
    ``S(t+1) = S(t) + (dv(t) + dv(t+1)) / 2 dt`` (into the two tensors ``out`` when given)."""
    if out is None:
        rel_next = leader_next - speed_next
        return rel_next, spacing + 0.5 * (rel_speed + rel_next) * dt
    rel_next, spacing_next = out
    torch.sub(leader_next, speed_next, out=rel_next)
    torch.add(rel_speed, rel_next, out=spacing_next).mul_(0.5).mul_(dt).add_(spacing)
    return rel_next, spacing_next


def push_history(history: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """Drop the oldest state of a ``(..., H, 3)`` window and append ``state`` ``(..., 3)``."""
    return torch.cat([history[..., 1:, :], state.unsqueeze(-2)], dim=-2)


def initial_history(state: torch.Tensor, length: int) -> torch.Tensor:
    """A window for the first step: the initial observed state repeated (docs/deviations.md)."""
    return state.unsqueeze(-2).expand(*state.shape[:-1], length, state.shape[-1]).clone()


@dataclass
class Rollout:
    """Simulated trajectories ``(M, P, T)`` beside the observed ones they are judged against."""

    speed: torch.Tensor
    rel_speed: torch.Tensor
    spacing: torch.Tensor
    acceleration: torch.Tensor  # the action applied at each step (0 at the last step)
    observed: PeriodBatch  # broadcast to (M, P, T)
    collided: torch.Tensor  # (M, P) bool: spacing <= 0 on a real sample
    collision_step: torch.Tensor  # (M, P) long: first such step, -1 if none

    @property
    def mask(self) -> torch.Tensor:
        return self.observed.mask


def broadcast_batch(batch: PeriodBatch, n_models: int) -> PeriodBatch:
    """View a batch as ``(M, P, T)``; a shared ``(P, T)`` batch is expanded without copying."""
    if batch.v_leader.dim() == 3:
        if batch.v_leader.shape[0] != n_models:
            raise ValueError(f"batch has {batch.v_leader.shape[0]} rows of periods for {n_models} models")
        return batch
    if batch.v_leader.dim() != 2:
        raise ValueError(f"batch tensors must be (P, T) or (M, P, T), got {tuple(batch.v_leader.shape)}")
    return PeriodBatch(
        *(getattr(batch, f).unsqueeze(0).expand(n_models, *getattr(batch, f).shape) for f in PeriodBatch._fields())
    )


def simulate(policy: Policy, batch: PeriodBatch, n_models: int = 1, dt: float = DT,
             grad: bool = False) -> Rollout:
    """Roll ``policy`` out over every period of ``batch`` from the observed initial states.

    ``n_models`` is the policy's model dimension M (1 for a single model). With ``grad=False``
    (the default) no autograd graph is kept.
    """
    obs = broadcast_batch(batch, n_models)
    with torch.set_grad_enabled(grad):
        return _simulate(policy, obs, dt)


def _simulate(policy: Policy, obs: PeriodBatch, dt: float) -> Rollout:
    if torch.is_grad_enabled():
        return _simulate_autograd(policy, obs, dt)
    return _simulate_preallocated(policy, obs, dt)


def _simulate_autograd(policy: Policy, obs: PeriodBatch, dt: float) -> Rollout:
    """Builds every state as a new tensor, so autograd can differentiate through the rollout."""
    M, P, T = obs.v_leader.shape
    speed = obs.v_follower[..., 0]
    spacing = obs.spacing[..., 0]
    rel = obs.v_leader[..., 0] - speed
    state = torch.stack([speed, rel, spacing], dim=-1)
    window = initial_history(state, policy.history)
    memory = policy.initial_memory((M, P), speed)
    speeds, rels, spacings, accs = [speed], [rel], [spacing], []
    for t in range(T - 1):
        acc, memory = policy.act(window, memory)
        speed, rel, spacing = kinematic_step(speed, rel, spacing, obs.v_leader[..., t + 1], acc, dt)
        accs.append(acc)
        speeds.append(speed)
        rels.append(rel)
        spacings.append(spacing)
        if t < T - 2:
            window = push_history(window, torch.stack([speed, rel, spacing], dim=-1))
    accs.append(torch.zeros_like(speed))
    out = [torch.stack(x, dim=-1) for x in (speeds, rels, spacings, accs)]
    return _rollout(*out, obs=obs)


def _simulate_preallocated(policy: Policy, obs: PeriodBatch, dt: float) -> Rollout:
    """The same rollout without autograd, 2-3x faster (a GA evaluates ~10^3 populations).

    States live in one time-major buffer ``(H - 1 + T, 3, M, P)`` whose first ``H`` rows hold the
    initial state (the repeated first window). Each step writes one contiguous row, and the
    policy's window is a zero-copy view of the last ``H`` rows, so there is no per-step
    stacking and no final strided copy. The returned trajectories are ``(M, P, T)`` views of
    that buffer: same values and shapes as the autograd path, but not contiguous (use
    ``reshape``, not ``view``).

    A policy whose ``models_innermost`` attribute is true (the IDM) gets a buffer with the models
    as its innermost dimension, ``(H - 1 + T, 3, P, M)`` seen through ``(..., M, P)`` views: its
    per-model parameters are ``(M, 1)`` columns, and with P innermost every elementwise op
    broadcast such a column over rows of only P (say 14) elements, which vectorises badly; with M
    innermost a GA generation (M = 900, P = 14-32) ran 1.3x faster. Networks, which gather each
    window into ``(M, P, features)`` rows, are ~20% faster with P innermost, the default. The
    values are the same either way (elementwise ops, same order).
    """
    M, P, T = obs.v_leader.shape
    H = policy.history
    speed = obs.v_follower[..., 0]
    spacing = obs.spacing[..., 0]
    rel = obs.v_leader[..., 0] - speed
    models_inner = bool(getattr(policy, "models_innermost", False))

    def buffer(*lead: int) -> torch.Tensor:  # (*lead, M, P) in the chosen memory order
        if models_inner:
            return speed.new_empty((*lead, P, M)).transpose(-1, -2)
        return speed.new_empty((*lead, M, P))

    def time_major(x: torch.Tensor) -> torch.Tensor:  # per-model (M, P, T) data -> (T, M, P), same order
        return x.permute(2, 1, 0).contiguous().transpose(1, 2) if models_inner else x.permute(2, 0, 1).contiguous()

    states = buffer(H - 1 + T, 3)
    states[:H] = torch.stack([speed, rel, spacing])
    accs = buffer(T)
    accs[T - 1] = 0.0
    # Leader speeds time-major; periods shared by all models stay (T, P) and broadcast.
    shared = obs.v_leader.stride(0) == 0
    leader = obs.v_leader[0].t().contiguous() if shared else time_major(obs.v_leader)
    # Collisions: a running minimum of the spacing over real samples (two small ops a step);
    # the first collision step is looked up afterwards, only for the periods that collided.
    mask = obs.mask[0].t().unsqueeze(1).contiguous() if shared else time_major(obs.mask)
    padded = not bool(mask.all())
    lowest = buffer()
    lowest.copy_(torch.where(mask[0], spacing, torch.inf) if padded else spacing)
    memory = policy.initial_memory((M, P), speed)
    for t in range(T - 1):
        window = states[t:t + H].permute(2, 3, 0, 1)
        acc, memory = policy.act(window, memory)
        speed, rel, spacing = kinematic_step(speed, rel, spacing, leader[t + 1], acc, dt, out=states[t + H].unbind(0))
        accs[t] = acc
        torch.minimum(lowest, torch.where(mask[t + 1], spacing, torch.inf) if padded else spacing, out=lowest)
    # minimum propagates NaN: a period whose spacing went NaN is checked sample by sample below,
    # so that a collision before the NaN still counts and the NaN itself does not (autograd path).
    collided = lowest <= 0
    first = torch.full_like(collided, -1, dtype=torch.long)
    suspect = collided | torch.isnan(lowest)
    if suspect.any():
        m_idx, p_idx = suspect.nonzero(as_tuple=True)
        hit = (states[H - 1:, 2, m_idx, p_idx] <= 0) & mask.expand(T, M, P)[:, m_idx, p_idx]
        hit_any = hit.any(dim=0)
        collided[m_idx, p_idx] = hit_any
        first[m_idx, p_idx] = torch.where(hit_any, hit.to(torch.uint8).argmax(dim=0), -1)
    traj = states[H - 1:].permute(1, 2, 3, 0)  # (3, M, P, T)
    return Rollout(traj[0], traj[1], traj[2], accs.permute(1, 2, 0), observed=obs, collided=collided,
                   collision_step=first)


def _rollout(speed, rel_speed, spacing, acceleration, obs: PeriodBatch) -> Rollout:
    collided, first = collisions(spacing, obs.mask)
    return Rollout(speed, rel_speed, spacing, acceleration, observed=obs, collided=collided, collision_step=first)


def collisions(spacing: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The collision accounting of every rollout: ``(..., T)`` spacings -> (collided: spacing <= 0 on
    a real sample, bool ``(...)``; the first such step, -1 if none)."""
    crashed = (spacing <= 0) & mask
    collided = crashed.any(dim=-1)
    first = torch.where(collided, crashed.to(torch.uint8).argmax(dim=-1), torch.full_like(collided, -1, dtype=torch.long))
    return collided, first
