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

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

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
    values are the same, see :func:`step_vehicles`).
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
    """The same rollout without autograd, 2-3x faster (a GA evaluates ~10^3 populations): the
    core, :func:`step_vehicles`, with every vehicle behind its own replayed leader (a platoon of
    one). The trajectories are views of the core's buffer: same values and shapes as the autograd
    path, but not contiguous (use ``reshape``, not ``view``)."""
    core = step_vehicles([Group(policy, None, None)], obs.v_follower[..., 0], obs.spacing[..., 0],
                         obs.v_leader.shape[-1], leader=obs.v_leader, mask=obs.mask, dt=dt,
                         models_innermost=bool(getattr(policy, "models_innermost", False)))
    return Rollout(core.speed, core.rel_speed, core.spacing, core.acceleration, observed=obs,
                   collided=core.collided, collision_step=core.collision_step)


@dataclass
class Group:
    """One ``act`` call per step of :func:`step_vehicles`: ``policy`` (M models) on the vehicles
    ``cells`` ``(M, P)`` (flat indices into the ``(R, C)`` grid; None: the whole grid, seen as
    ``M, P = R, C``); ``valid`` marks the real cells of a padded table."""

    policy: Policy
    cells: torch.Tensor | None
    valid: torch.Tensor | None


class Stepped(NamedTuple):
    """What :func:`step_vehicles` returns: trajectories ``(R, C, T)`` (views of its buffer) and the
    collision accounting ``(R, C)``."""

    speed: torch.Tensor
    rel_speed: torch.Tensor
    spacing: torch.Tensor
    acceleration: torch.Tensor  # the action applied at each step (0 at the last step)
    collided: torch.Tensor  # bool: spacing <= 0 on a real sample
    collision_step: torch.Tensor  # long: first such step, -1 if none


def step_vehicles(groups: Sequence[Group], speed0: torch.Tensor, spacing0: torch.Tensor, steps: int, *,
                  ahead: torch.Tensor | None = None, leader: torch.Tensor | None = None,
                  mask: torch.Tensor | None = None, dt: float = DT, models_innermost: bool = False,
                  progress: bool = False, desc: str = "") -> Stepped:
    """The stepping core of every rollout without autograd: a grid of ``(R, C)`` vehicles, each
    behind what it names as ahead, moved ``steps - 1`` times by Eq. 3 (:func:`advance_speed`, then
    the speeds ahead, then :func:`advance_gap`).

    ``ahead`` ``(R * C,)`` long: the flat index of the simulated vehicle each vehicle follows, or
    -1 where it follows a replayed leader; None: every vehicle follows its replayed leader (the
    open loop: :func:`simulate` is this with M x P vehicles). ``leader``: the replayed speeds,
    batch-major: ``(R, C, T)`` (rows may be stride-0 expansions: periods shared by all models)
    when ``ahead`` is None, else ``(K, T)`` for the K vehicles with ``ahead == -1`` in flat order
    (a platoon's leaders; a ring has none). ``mask`` ``(R, C, T)`` bool: the real samples (None:
    all), the only ones counted as collisions. Each vehicle starts from ``speed0``/``spacing0``
    ``(R, C)`` and the speed ahead at t = 0.

    ``groups``: the ``act`` calls of one step (:meth:`carfollow.sim.chain.Drivers.groups`; the
    open loop's one policy is ``[Group(policy, None, None)]``). States live in one time-major
    buffer ``(H - 1 + T, 3, R, C)`` whose first H rows repeat the initial state (the first window,
    docs/deviations.md), H the longest history of the groups; each step writes one row, and a
    group's window is a zero-copy view of its last rows (or, for a policy driving only some
    vehicles, a gather), so there is no per-step stacking and no final strided copy.

    ``models_innermost`` (what :func:`simulate` passes for a policy with that attribute, the IDM):
    the buffer's memory holds the grid as ``(C, R)``, seen through ``(..., R, C)`` views. Its
    per-model parameters are ``(M, 1)`` columns, and with P innermost every elementwise op
    broadcast such a column over rows of only P (say 14) elements, which vectorises badly; with M
    innermost a GA generation (M = 900, P = 14-32) ran 1.3x faster. Networks, which gather each
    window into ``(M, P, features)`` rows, are ~20% faster with P innermost, the default. The
    values are the same either way (elementwise ops, same order). Only for one whole-grid group.
    """
    R, C = speed0.shape
    T = int(steps)
    if T < 1:
        raise ValueError(f"need at least one step, got {T}")
    whole = len(groups) == 1 and groups[0].cells is None
    if models_innermost and not (whole and ahead is None):
        raise ValueError("models_innermost needs one policy driving the whole grid, every vehicle behind a replayed leader")
    if ahead is not None and tuple(ahead.shape) != (R * C,):
        raise ValueError(f"ahead must name one vehicle or -1 for each of the {R * C} vehicles, got {tuple(ahead.shape)}")
    replayed = R * C if ahead is None else int((ahead < 0).sum())
    if replayed and (leader is None or leader.shape[-1] != T or (ahead is not None and leader.shape[0] != replayed)):
        raise ValueError(f"{replayed} vehicle(s) follow a replayed leader: leader must be "
                         f"{'(R, C, T)' if ahead is None else (replayed, T)}, got "
                         f"{None if leader is None else tuple(leader.shape)}")
    H = max(int(g.policy.history) for g in groups)
    dtype, device = speed0.dtype, speed0.device

    def buffer(*lead: int) -> torch.Tensor:  # (*lead, R, C) in the chosen memory order
        if models_innermost:
            return speed0.new_empty((*lead, C, R)).transpose(-1, -2)
        return speed0.new_empty((*lead, R, C))

    def time_major(x: torch.Tensor) -> torch.Tensor:  # (R, C, T) -> (T, R, C), the buffer's order
        if x.dim() == 3 and x.stride(0) == 0:  # shared by every row: stays (T, 1, C) and broadcasts
            return x[0].t().unsqueeze(1).contiguous()
        return x.permute(2, 1, 0).contiguous().transpose(1, 2) if models_innermost else x.permute(2, 0, 1).contiguous()

    with torch.no_grad():
        if ahead is None:
            leader_tm = time_major(leader.to(dtype=dtype, device=device))
            lead = leader_tm[0]
        else:
            ahead = ahead.to(device)
            heads = (ahead < 0).nonzero(as_tuple=True)[0]
            source = ahead.clamp_min(0)
            lead = speed0.reshape(-1)[source]
            if len(heads):
                leader_tm = leader.to(dtype=dtype, device=device).t().contiguous()  # (T, K)
                lead[heads] = leader_tm[0]
            lead = lead.view(R, C)
        spacing = spacing0.to(dtype)
        states = buffer(H - 1 + T, 3)
        states[:H] = torch.stack([speed0, lead - speed0, spacing])
        accs = buffer(T)
        accs[T - 1] = 0.0
        # Collisions: a running minimum of the spacing over real samples (one or two small ops a
        # step); the first collision step is looked up afterwards, only for the vehicles that collided.
        mask_tm = None if mask is None else time_major(mask.to(device))
        padded = mask_tm is not None and not bool(mask_tm.all())
        lowest = buffer()
        lowest.copy_(torch.where(mask_tm[0], spacing, torch.inf) if padded else spacing)
        memories = [g.policy.initial_memory((R, C) if g.cells is None else tuple(g.cells.shape), speed0)
                    for g in groups]
        if not models_innermost:
            flat = states.view(H - 1 + T, 3, R * C)
        if not whole:
            acc_flat = speed0.new_empty(R * C)
            cells = [(g.cells.reshape(-1).to(device), (g.cells[g.valid] if g.valid is not None else g.cells.reshape(-1)).to(device),
                      None if g.valid is None else g.valid.to(device)) for g in groups]
        # Views made once (each indexing op costs about as much as an elementwise op on a few
        # thousand vehicles): every row's three state channels, the window source ``(R, C, H - 1 + T, 3)``,
        # the leader-speed and acceleration rows.
        rows = [r.unbind(0) for r in states.unbind(0)]
        window_source = states.permute(2, 3, 0, 1)
        acc_rows = accs.unbind(0)
        leader_rows = leader_tm.unbind(0) if ahead is None or len(heads) else None
        if ahead is not None:
            lead_flat = lead.view(-1)
            speed_rows = flat[:, 0].unbind(0)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=T - 1, desc=desc, unit="step", leave=False, mininterval=1.0)
        for t in range(T - 1):
            row = t + H - 1
            if whole:
                group = groups[0]
                acc, memories[0] = group.policy.act(window_source[:, :, row + 1 - H:row + 1], memories[0])
            else:
                for g, group in enumerate(groups):
                    h = int(group.policy.history)
                    gather, scatter, valid = cells[g]
                    M, P = group.cells.shape
                    window = flat[row + 1 - h:row + 1][..., gather].view(h, 3, M, P).permute(2, 3, 0, 1)
                    acc, memories[g] = group.policy.act(window, memories[g])
                    acc_flat[scatter] = acc.reshape(-1) if valid is None else acc[valid]
                acc = acc_flat.view(R, C)
            now, nxt = rows[row], rows[row + 1]
            speed_next = advance_speed(now[0], acc, dt, out=nxt[0])
            if ahead is None:
                lead = leader_rows[t + 1]
            else:
                torch.index_select(speed_rows[row + 1], 0, source, out=lead_flat)
                if leader_rows is not None:
                    lead_flat.index_copy_(0, heads, leader_rows[t + 1])
            spacing = advance_gap(now[1], now[2], lead, speed_next, dt, out=(nxt[1], nxt[2]))[1]
            acc_rows[t].copy_(acc)
            torch.minimum(lowest, torch.where(mask_tm[t + 1], spacing, torch.inf) if padded else spacing, out=lowest)
            if bar is not None and t % 100 == 99:
                bar.update(100)
        if bar is not None:
            bar.close()
        # minimum propagates NaN: a vehicle whose spacing went NaN is checked sample by sample below,
        # so that a collision before the NaN still counts and the NaN itself does not (autograd path).
        collided = lowest <= 0
        first = torch.full_like(collided, -1, dtype=torch.long)
        suspect = collided | torch.isnan(lowest)
        if suspect.any():
            r_idx, c_idx = suspect.nonzero(as_tuple=True)
            hit = states[H - 1:, 2, r_idx, c_idx] <= 0
            if mask_tm is not None:
                hit &= mask_tm.expand(T, R, C)[:, r_idx, c_idx]
            hit_any = hit.any(dim=0)
            collided[r_idx, c_idx] = hit_any
            first[r_idx, c_idx] = torch.where(hit_any, hit.to(torch.uint8).argmax(dim=0), -1)
    traj = states[H - 1:].permute(1, 2, 3, 0)  # (3, R, C, T)
    return Stepped(traj[0], traj[1], traj[2], accs.permute(1, 2, 0), collided, first)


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
