"""The one simulator in closed loop: platoons behind a replayed leader, and ring roads.

A *platoon* is N simulated vehicles behind a leader whose speed is replayed (observed, or one of
the synthetic profiles of :mod:`carfollow.sim.leaders`): vehicle 1 follows the leader, vehicle
i follows the *simulated* vehicle i - 1. A *ring* is N simulated vehicles on a circuit of length
L: vehicle 0 follows vehicle N - 1. Both are batched over B platoons / rings, and both are one call
of the open-loop simulator's own stepping core, :func:`~carfollow.sim.simulator.step_vehicles`
(each vehicle names the vehicle ahead, or the replayed leader), so they move every vehicle by the
paper's Eq. 3 with the same collision accounting. A platoon of one vehicle is exactly
:func:`~carfollow.sim.simulator.simulate` (tested bit for bit for every model kind).

Conventions (docs/traffic.md): the state of every vehicle is the package's ``(speed, rel_speed,
spacing)``, ``spacing`` the net gap from the vehicle's front bumper to the rear bumper of the
vehicle ahead (docs/data.md). Positions are front bumpers; all vehicles have the length
``vehicle_length``, so ``x_ahead - x = spacing + vehicle_length`` and on a ring
``sum(spacing) + N * vehicle_length = L``. Vehicle indices in a platoon's tensors are 0..N-1 for
followers 1..N (the leader is not a simulated vehicle).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..data.dataset import DT
from .simulator import Group, Policy, step_vehicles


@dataclass
class Drivers:
    """Which policy drives each vehicle: ``policies[index[b, i]]`` drives vehicle i of platoon / ring b.

    Every policy holds one model (``M = 1``, as :func:`~carfollow.models.checkpoint.load_policy`
    returns). The vehicles driven by one policy *object* are evaluated together, in one ``act``
    call per step, whatever their platoon or position; distinct objects of one kind are stacked
    into one call too (``stack``, see :meth:`groups`).
    """

    policies: Sequence[Policy]
    index: torch.Tensor  # (B, N) long
    stack: bool = True
    """Stack distinct policies of one kind into one M-model policy (one ``act`` call for all)."""

    def __post_init__(self):
        self.index = torch.as_tensor(self.index, dtype=torch.long)
        if self.index.dim() != 2:
            raise ValueError(f"Drivers.index must be (B, N), got {tuple(self.index.shape)}")
        if len(self.policies) == 0:
            raise ValueError("Drivers needs at least one policy")
        if self.index.numel() and (int(self.index.min()) < 0 or int(self.index.max()) >= len(self.policies)):
            raise ValueError(f"Drivers.index refers to policies outside 0..{len(self.policies) - 1}")

    @classmethod
    def uniform(cls, policy: Policy, batch: int, n: int) -> Drivers:
        """One policy drives every vehicle (one ``act`` call per step)."""
        return cls([policy], torch.zeros(batch, n, dtype=torch.long))

    @classmethod
    def per_vehicle(cls, policies: Sequence[Policy], batch: int) -> Drivers:
        """Vehicle i of every platoon / ring is driven by ``policies[i]``."""
        return cls(list(policies), torch.arange(len(policies)).expand(batch, -1).clone())

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.index.shape)

    def groups(self) -> list[Group]:
        """The ``act`` calls of one step: the vehicles of each policy object, and, with ``stack``,
        the objects of one kind stacked into one policy of M models
        (:func:`carfollow.models.stacking.stack`)."""
        flat = self.index.reshape(-1)
        by_object: dict[int, list[int]] = {}
        objects: dict[int, Policy] = {}
        for k, p in enumerate(self.policies):
            by_object.setdefault(id(p), []).append(k)
            objects.setdefault(id(p), p)
        cells = {key: torch.isin(flat, torch.as_tensor(ks)).nonzero(as_tuple=True)[0] for key, ks in by_object.items()}
        used = [key for key in by_object if len(cells[key])]
        if len(used) == 1 and len(cells[used[0]]) == len(flat):
            return [Group(objects[used[0]], None, None)]
        if not self.stack:
            return [Group(objects[key], cells[key].unsqueeze(0), None) for key in used]
        from ..models.stacking import stack

        by_type: dict[tuple, list[int]] = {}
        for key in used:
            p = objects[key]
            by_type.setdefault((type(p), int(p.history)), []).append(key)
        out = []
        for keys in by_type.values():
            stacked = stack([objects[k] for k in keys]) if len(keys) > 1 else None
            if stacked is None:
                out += [Group(objects[k], cells[k].unsqueeze(0), None) for k in keys]
                continue
            width = max(len(cells[k]) for k in keys)
            table = torch.stack([torch.cat([cells[k], cells[k][:1].expand(width - len(cells[k]))]) for k in keys])
            valid = torch.stack([torch.arange(width) < len(cells[k]) for k in keys])
            out.append(Group(stacked, table, None if bool(valid.all()) else valid))
        return out


@dataclass
class ChainRollout:
    """Closed-loop trajectories ``(B, N, T)`` of every simulated vehicle."""

    speed: torch.Tensor
    rel_speed: torch.Tensor
    spacing: torch.Tensor
    acceleration: torch.Tensor  # the action applied at each step (0 at the last step)
    mask: torch.Tensor  # (B, T) bool: real samples (a replayed leader may be padded)
    collided: torch.Tensor  # (B, N) bool: spacing <= 0 on a real sample
    collision_step: torch.Tensor  # (B, N) long: first such step, -1 if none
    vehicle_length: float
    dt: float
    leader_speed: torch.Tensor | None = None  # (B, T) for a platoon, None for a ring
    ring_length: torch.Tensor | None = None  # (B,) for a ring, None for a platoon

    @property
    def n_vehicles(self) -> int:
        return self.speed.shape[1]

    def positions(self) -> torch.Tensor:
        """Front-bumper positions ``(B, N, T)``, m, not wrapped (a ring's: take ``% ring_length``).

        At t = 0 the vehicles stand where their gaps put them (a platoon's leader front bumper at 0,
        a ring's vehicle 0 at 0, each vehicle ``spacing + vehicle_length`` behind the one ahead);
        then every vehicle moves by the trapezoid of its own speed, the integral Eq. 3's spacing
        update implies, so position differences reproduce the simulated spacings (tested).
        """
        s0 = self.spacing[..., 0] + self.vehicle_length
        if self.ring_length is None:
            x0 = -torch.cumsum(s0, dim=1)
        else:
            x0 = -torch.cumsum(torch.cat([torch.zeros_like(s0[:, :1]), s0[:, 1:]], dim=1), dim=1)
        steps = 0.5 * (self.speed[..., 1:] + self.speed[..., :-1]) * self.dt
        return torch.cat([x0.unsqueeze(-1), x0.unsqueeze(-1) + torch.cumsum(steps, dim=-1)], dim=-1)


def simulate_platoon(drivers: Drivers, leader: torch.Tensor, speed0: torch.Tensor, spacing0: torch.Tensor,
                     mask: torch.Tensor | None = None, vehicle_length: float = 5.0, dt: float = DT,
                     progress: bool = False, desc: str = "platoon") -> ChainRollout:
    """N vehicles behind a replayed leader, B platoons at once.

    ``leader`` ``(B, T)`` is the leader's speed; ``speed0``/``spacing0`` ``(B, N)`` the followers'
    initial speeds and gaps; ``mask`` ``(B, T)`` the real samples (default all; padded steps are
    simulated and never counted as collisions).
    """
    leader = torch.as_tensor(leader)
    if leader.dim() != 2 or leader.shape[0] != speed0.shape[0]:
        raise ValueError(f"leader must be (B, T) with B = {speed0.shape[0]}, got {tuple(leader.shape)}")
    return _roll(drivers, speed0, spacing0, leader.shape[1], leader=leader, mask=mask,
                 vehicle_length=vehicle_length, dt=dt, progress=progress, desc=desc)


def simulate_ring(drivers: Drivers, length: torch.Tensor | float, speed0: torch.Tensor, spacing0: torch.Tensor,
                  steps: int, vehicle_length: float = 5.0, dt: float = DT, progress: bool = False,
                  desc: str = "ring", check_closure: bool = True) -> ChainRollout:
    """N vehicles on a circuit, B rings at once: vehicle 0 follows vehicle N - 1.

    ``length`` (scalar or ``(B,)``) is each ring's circumference; ``speed0``/``spacing0`` ``(B, N)``
    the initial state, whose gaps must close the ring: ``sum(spacing0) + N * vehicle_length = L``
    (checked to 1e-6 m unless ``check_closure=False``). ``steps`` samples are simulated (t = 0 included).
    """
    B, N = speed0.shape
    length = torch.as_tensor(length, dtype=speed0.dtype).expand(B).clone()
    if check_closure:
        closure = spacing0.sum(dim=1) + N * vehicle_length - length
        if closure.abs().max() > 1e-6 * max(1.0, float(length.max())):
            raise ValueError(f"the initial gaps do not close the ring: sum(spacing0) + N * vehicle_length - L = "
                             f"{float(closure.abs().max()):.3g} m (see ring_start)")
    return _roll(drivers, speed0, spacing0, steps, ring_length=length, vehicle_length=vehicle_length, dt=dt,
                 progress=progress, desc=desc)


def _roll(drivers: Drivers, speed0: torch.Tensor, spacing0: torch.Tensor, T: int, leader=None, ring_length=None,
          mask=None, vehicle_length: float = 5.0, dt: float = DT, progress: bool = False, desc: str = "") -> ChainRollout:
    """A platoon or a ring as the one stepping core sees it (:func:`~carfollow.sim.simulator.step_vehicles`):
    the ``B * N`` vehicles as one row of cells, vehicle i behind vehicle i - 1 of its platoon /
    ring, and vehicle 0 behind the replayed leader (a platoon) or vehicle N - 1 (a ring)."""
    B, N = speed0.shape
    if drivers.shape != (B, N):
        raise ValueError(f"drivers are {drivers.shape} but the initial state is {(B, N)}")
    if spacing0.shape != (B, N):
        raise ValueError(f"spacing0 must be {(B, N)}, got {tuple(spacing0.shape)}")
    if T < 1:
        raise ValueError(f"need at least one step, got {T}")
    real = torch.ones(B, T, dtype=torch.bool) if mask is None else torch.as_tensor(mask, dtype=torch.bool)
    if real.shape != (B, T):
        raise ValueError(f"mask must be {(B, T)}, got {tuple(real.shape)}")
    ahead = torch.arange(-1, N - 1) % N + N * torch.arange(B).unsqueeze(1)  # (B, N) flat indices
    if leader is not None:
        ahead[:, 0] = -1
    cells = None if mask is None else real.to(speed0.device).unsqueeze(1).expand(B, N, T).reshape(1, B * N, T)
    core = step_vehicles(drivers.groups(), speed0.reshape(1, B * N), spacing0.reshape(1, B * N), T,
                         ahead=ahead.reshape(-1), leader=leader, mask=cells, dt=dt, progress=progress, desc=desc)
    speed, rel, spacing, acc = (x.view(B, N, T) for x in core[:4])
    return ChainRollout(speed, rel, spacing, acc, mask=real, collided=core.collided.view(B, N),
                        collision_step=core.collision_step.view(B, N), vehicle_length=float(vehicle_length),
                        dt=float(dt), leader_speed=None if leader is None else leader, ring_length=ring_length)


def equilibrium_gap(policy: Policy, speed: float | torch.Tensor, lo: float = 0.5, hi: float = 200.0,
                    points: int = 4000, dtype=torch.float64) -> torch.Tensor:
    """The gap at which ``policy`` holds ``speed`` behind a leader at the same speed (acceleration 0).

    Evaluated on a grid of gaps in ``[lo, hi]`` m (states repeated over the policy's window, memory
    fresh): the first gap where the acceleration turns from negative to non-negative, linearly
    interpolated; where it never does, the gap of the smallest ``|acceleration|`` (a learned
    model need not have an exact equilibrium: the platoon experiments start from this and settle
    during their warm-up, docs/traffic.md).
    """
    v = torch.as_tensor(speed, dtype=dtype).reshape(-1)
    gaps = torch.linspace(lo, hi, points, dtype=dtype)
    V, S = torch.meshgrid(v, gaps, indexing="ij")
    acc = _act_on(policy, V.reshape(-1), torch.zeros_like(V).reshape(-1), S.reshape(-1)).reshape(V.shape)
    out = torch.empty_like(v)
    for k in range(len(v)):
        a = acc[k]
        up = ((a[:-1] < 0) & (a[1:] >= 0)).nonzero(as_tuple=True)[0]
        if len(up):
            j = int(up[0])
            out[k] = gaps[j] + (gaps[j + 1] - gaps[j]) * (-a[j]) / (a[j + 1] - a[j])
        else:
            out[k] = gaps[int(a.abs().argmin())]
    return out


def _act_on(policy: Policy, v: torch.Tensor, dv: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """One ``act`` on stationary windows ``(1, n, history, 3)`` of the given states, fresh memory."""
    state = torch.stack([v, dv, s], dim=-1)
    window = state.unsqueeze(-2).expand(-1, int(policy.history), 3).unsqueeze(0)
    with torch.no_grad():
        acc, _ = policy.act(window, policy.initial_memory((1, len(v)), v))
    return acc[0].to(v.dtype)


def ring_start(drivers: Drivers, length: float | Sequence[float], vehicle_length: float = 5.0,
               speed: float | Sequence[float] | None = None, kick: float = 1.0,
               dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """Initial ``(speed0, spacing0)`` ``(B, N)`` of rings: uniform gaps ``L / N - vehicle_length``,
    every vehicle at ``speed`` (default: each ring's median over its vehicles' equilibrium speeds
    at that gap), then vehicle 0 moved ``kick`` m forward (its gap shrinks and vehicle 1's grows by
    ``kick``: the ring still closes). Sugiyama et al. (2008) started their cars so, near uniform."""
    B, N = drivers.shape
    L = torch.as_tensor(length, dtype=dtype).expand(B).clone()
    gap = L / N - vehicle_length
    if (gap <= kick).any():
        raise ValueError(f"rings of {N} vehicles of {vehicle_length} m need L > {N * (vehicle_length + kick)} m")
    spacing0 = gap.unsqueeze(1).expand(B, N).clone()
    spacing0[:, 0] -= kick
    if N > 1:
        spacing0[:, 1] += kick
    if speed is None:
        v_eq = torch.empty(B, N, dtype=dtype)
        for k, p in enumerate(drivers.policies):
            cells = drivers.index == k
            rings = cells.any(dim=1).nonzero(as_tuple=True)[0]
            if len(rings):
                v_ring = torch.zeros(B, dtype=dtype)
                v_ring[rings] = equilibrium_speed(p, gap[rings]).to(dtype)
                v_eq[cells] = v_ring.unsqueeze(1).expand(B, N)[cells]
        v = v_eq.median(dim=1).values
    else:
        v = torch.as_tensor(speed, dtype=dtype).expand(B)
    return v.unsqueeze(1).expand(B, N).clone(), spacing0


def equilibrium_speed(policy: Policy, gap: torch.Tensor, hi: float = 40.0, points: int = 2001) -> torch.Tensor:
    """The speed ``policy`` holds at ``gap`` behind a leader at the same speed (acceleration 0):
    on a grid of speeds in ``[0, hi]`` m/s, the first one where the acceleration turns from
    non-negative to negative, interpolated; 0 where it brakes even at standstill, ``hi`` where it
    never does."""
    gap = torch.as_tensor(gap, dtype=torch.float64).reshape(-1)
    speeds = torch.linspace(0.0, hi, points, dtype=torch.float64)
    S, V = torch.meshgrid(gap, speeds, indexing="ij")
    acc = _act_on(policy, V.reshape(-1), torch.zeros_like(V).reshape(-1), S.reshape(-1)).reshape(S.shape)
    out = torch.empty_like(gap)
    for k in range(len(gap)):
        a = acc[k]
        down = ((a[:-1] >= 0) & (a[1:] < 0)).nonzero(as_tuple=True)[0]
        if a[0] < 0:
            out[k] = 0.0
        elif len(down):
            j = int(down[0])
            out[k] = speeds[j] + (speeds[j + 1] - speeds[j]) * a[j] / (a[j] - a[j + 1])
        else:
            out[k] = hi
    return out


__all__ = ["ChainRollout", "Drivers", "Group", "equilibrium_gap", "equilibrium_speed", "ring_start",
           "simulate_platoon", "simulate_ring"]
