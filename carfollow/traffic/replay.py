"""Closed-loop platoon replay against observation.

For every platoon of a dataset with the platoon columns (docs/data.md), the observed first car
(the leader of position 1) is replayed, and each observed follower is replaced by its driver's
model, following the *simulated* car ahead. Each simulated follower is then scored against its
own observed trajectory with :mod:`carfollow.sim.metrics`, as open-loop scoring does; the
open-loop score of the same periods (each follower behind its observed leader) is computed
beside it, so the table shows what closing the loop costs.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..data.dataset import Period, PeriodBatch
from ..sim.chain import Drivers, simulate_platoon
from ..sim.metrics import evaluate_groups
from ..sim.simulator import Policy, Rollout, simulate


def replay_platoons(policies: dict[str, Policy], platoons: Sequence[Sequence[Period]], dtype=torch.float64,
                    progress: bool = False) -> dict:
    """Scores per driver and per platoon position, closed loop and open loop.

    ``platoons``: each a list of periods ordered by position (``Dataset.platoons().values()``), all
    of the same length K; every driver must have a policy. Returns ``{"closed": {driver: metrics},
    "open": {...}, "closed_by_position": {k: metrics}, "open_by_position": {...}, "platoons": n}``.
    """
    platoons = [list(p) for p in platoons]
    if not platoons:
        raise ValueError("no platoons to replay")
    K = len(platoons[0])
    if any(len(p) != K for p in platoons):
        raise ValueError(f"platoons of different sizes {sorted({len(p) for p in platoons})}: replay one size at a time")
    missing = sorted({q.driver for p in platoons for q in p if q.driver not in policies})
    if missing:
        raise KeyError(f"no model for driver(s) {missing}")
    order = sorted(policies)
    flat = [q for p in platoons for q in p]  # (B * K) periods, platoon-major
    obs = PeriodBatch.from_periods(flat, dtype=dtype)  # (B*K, T)
    B, T = len(platoons), obs.v_leader.shape[-1]
    view = lambda x: x.view(B, K, T)  # noqa: E731
    index = torch.tensor([[order.index(q.driver) for q in p] for p in platoons])
    drivers = Drivers([policies[d] for d in order], index)
    roll = simulate_platoon(drivers, view(obs.v_leader)[:, 0], view(obs.v_follower)[..., 0], view(obs.spacing)[..., 0],
                            mask=view(obs.mask)[:, 0], progress=progress, desc="platoon replay")
    closed = Rollout(roll.speed.reshape(1, B * K, T), roll.rel_speed.reshape(1, B * K, T),
                     roll.spacing.reshape(1, B * K, T), roll.acceleration.reshape(1, B * K, T),
                     observed=_expand(obs), collided=roll.collided.reshape(1, B * K),
                     collision_step=roll.collision_step.reshape(1, B * K))
    # open loop: each follower behind its observed leader, each driver's model on its own periods
    open_parts = {}
    for d in sorted({q.driver for q in flat}):
        idx = [i for i, q in enumerate(flat) if q.driver == d]
        open_parts[d] = (idx, simulate(policies[d], _select(obs, idx)))
    opened = _merge(open_parts, obs, B * K)
    drivers_of = sorted({q.driver for q in flat})
    by_driver = torch.tensor([drivers_of.index(q.driver) for q in flat])
    by_position = torch.tensor([k for _ in platoons for k in range(K)])
    out = {"platoons": B, "vehicles": K}
    for label, r in (("closed", closed), ("open", opened)):
        per_d = evaluate_groups(r, by_driver, len(drivers_of))
        out[label] = {d: _floats(per_d, j) for j, d in enumerate(drivers_of)}
        per_k = evaluate_groups(r, by_position, K)
        out[f"{label}_by_position"] = {k + 1: _floats(per_k, k) for k in range(K)}
    return out


def _floats(metrics: dict, j: int) -> dict:
    return {k: (int(v[0, j]) if k in ("collisions", "periods") else float(v[0, j])) for k, v in metrics.items()}


def _expand(batch: PeriodBatch) -> PeriodBatch:
    return PeriodBatch(*(getattr(batch, f).unsqueeze(0) for f in PeriodBatch._fields()))


def _select(batch: PeriodBatch, idx: list[int]) -> PeriodBatch:
    i = torch.as_tensor(idx)
    return PeriodBatch(*(getattr(batch, f)[i] for f in PeriodBatch._fields()))


def _merge(parts: dict, obs: PeriodBatch, n: int) -> Rollout:
    T = obs.v_leader.shape[-1]
    fields = {k: obs.v_leader.new_zeros(1, n, T) for k in ("speed", "rel_speed", "spacing", "acceleration")}
    collided = torch.zeros(1, n, dtype=torch.bool)
    first = torch.full((1, n), -1, dtype=torch.long)
    for idx, r in parts.values():
        i = torch.as_tensor(idx)
        for k in fields:
            fields[k][0, i] = getattr(r, k)[0]
        collided[0, i] = r.collided[0]
        first[0, i] = r.collision_step[0]
    return Rollout(**fields, observed=_expand(obs), collided=collided, collision_step=first)
