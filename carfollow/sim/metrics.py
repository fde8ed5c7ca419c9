"""Every error measure the package reports, computed from a :class:`Rollout` in one place.

RMSPE follows Eq. 5 and 6 of the paper: pooled over every observation of the evaluated set,
``sqrt(sum (x_sim - x_obs)^2 / sum x_obs^2)``, not the mean of per-period errors.
"""

from __future__ import annotations

import torch

from .simulator import Rollout

METRICS = ("spacing_rmspe", "speed_rmspe", "spacing_mse", "speed_mse", "collision_rate", "collisions", "periods",
           "samples")


def pooled_rmspe(sim: torch.Tensor, obs: torch.Tensor, mask: torch.Tensor, dims=(-2, -1)) -> torch.Tensor:
    """Eq. 5/6: root of summed squared error over summed squared observation, on masked samples."""
    m = mask.to(sim.dtype)
    num = ((sim - obs) ** 2 * m).sum(dim=dims)
    den = (obs ** 2 * m).sum(dim=dims)
    return torch.sqrt(num / den.clamp_min(torch.finfo(sim.dtype).tiny))


def squared_error_sum(sim: torch.Tensor, obs: torch.Tensor, mask: torch.Tensor, block: int = 8) -> torch.Tensor:
    """Eq. 5's numerator per model: ``sum over periods and time of mask * (sim - obs)^2``, ``(M,)``.

    ``sim`` is ``(M, P, T)``; ``obs`` and ``mask`` are ``(P, T)``, shared by every model. The
    same sum as in :func:`pooled_rmspe`, computed for large M (a GA population): time steps are
    taken ``block`` at a time, in (time, period, model) order (the
    preallocated simulator's storage for a ``models_innermost`` policy such as the IDM's; any
    layout works), so each block's differences are squared, masked and summed while they are
    still in cache, instead of four passes over the whole ``(M, P, T)`` array. Each model's sum
    is accumulated in the same order whatever M and its position among the models (tested), so a
    parameter set's fitness does not depend on how a population is batched.
    """
    M, P, T = sim.shape
    if obs.shape != (P, T) or mask.shape != (P, T):
        raise ValueError(f"obs and mask must be (P, T) = {(P, T)}, got {tuple(obs.shape)} and {tuple(mask.shape)}")
    if block < 1:
        raise ValueError(f"block must be at least 1, got {block}")
    time_major = sim.permute(2, 1, 0)  # (T, P, M); each time slice contiguous for a models_innermost rollout
    o = obs.t().to(sim.dtype).unsqueeze(-1)
    w = mask.t().to(sim.dtype).unsqueeze(-1)
    out = sim.new_zeros(M)
    for t in range(0, T, block):
        d = torch.sub(time_major[t:t + block], o[t:t + block])
        d.square_().mul_(w[t:t + block])
        # one contiguous row per model, summed along the row: the same summation order for a
        # model whatever M and its position (a reduction across rows depends on M's size)
        out.add_(d.reshape(-1, M).t().contiguous().sum(dim=1))
    return out


def masked_mse(sim: torch.Tensor, obs: torch.Tensor, mask: torch.Tensor, dims=(-2, -1)) -> torch.Tensor:
    m = mask.to(sim.dtype)
    return ((sim - obs) ** 2 * m).sum(dim=dims) / m.sum(dim=dims).clamp_min(1.0)


def evaluate(rollout: Rollout, per_period: bool = False) -> dict[str, torch.Tensor]:
    """Per-model metrics ``(M,)`` (or ``(M, P)`` with ``per_period=True``) of a rollout.

    ``collision_rate`` is the fraction of real (non-padding) periods in which the simulated
    spacing reached zero or below. ``spacing_mse`` / ``speed_mse`` are per-sample means over every
    sample of the evaluated periods pooled (FollowNet's test MSE); ``samples`` counts those
    samples, so that MSEs of several sets pool as a ``samples``-weighted mean.
    """
    obs = rollout.observed
    dims = (-1,) if per_period else (-2, -1)
    real = obs.lengths > 0
    collisions = rollout.collided & real
    out = {
        "spacing_rmspe": pooled_rmspe(rollout.spacing, obs.spacing, obs.mask, dims),
        "speed_rmspe": pooled_rmspe(rollout.speed, obs.v_follower, obs.mask, dims),
        "spacing_mse": masked_mse(rollout.spacing, obs.spacing, obs.mask, dims),
        "speed_mse": masked_mse(rollout.speed, obs.v_follower, obs.mask, dims),
    }
    out["samples"] = obs.mask.sum(dim=dims).to(torch.long).expand_as(out["spacing_mse"])
    if per_period:
        out["collisions"] = collisions.to(torch.long)
        out["periods"] = real.to(torch.long)
        out["collision_rate"] = collisions.to(rollout.speed.dtype)
    else:
        out["collisions"] = collisions.sum(dim=-1)
        out["periods"] = real.sum(dim=-1)
        out["collision_rate"] = out["collisions"] / out["periods"].clamp_min(1)
    return out


def summarize(metrics: dict[str, torch.Tensor]) -> list[dict[str, float]]:
    """Per-model metrics as plain floats, one dict per model, for logs and JSON."""
    n = next(iter(metrics.values())).shape[0]
    return [{k: (int(v[i]) if k in ("collisions", "periods", "samples") else float(v[i])) for k, v in metrics.items()}
            for i in range(n)]


def evaluate_groups(rollout: Rollout, groups: torch.Tensor, n_groups: int) -> dict[str, torch.Tensor]:
    """Pooled metrics per group of periods, ``(M, G)``: e.g. one model on all drivers' periods,
    scored driver by driver (the inter-driver matrices). ``groups`` maps each period to 0..G-1."""
    obs = rollout.observed
    m = obs.mask.to(rollout.speed.dtype)
    M = rollout.speed.shape[0]

    def per_group(x: torch.Tensor) -> torch.Tensor:  # (M, P) -> (M, G)
        return torch.zeros(M, n_groups, dtype=x.dtype).index_add_(1, groups, x)

    sse_s = per_group(((rollout.spacing - obs.spacing) ** 2 * m).sum(-1))
    sso_s = per_group((obs.spacing ** 2 * m).sum(-1))
    sse_v = per_group(((rollout.speed - obs.v_follower) ** 2 * m).sum(-1))
    sso_v = per_group((obs.v_follower ** 2 * m).sum(-1))
    n = per_group(m.sum(-1))
    real = (obs.lengths > 0)
    collisions = per_group((rollout.collided & real).to(m.dtype))
    periods = per_group(real.to(m.dtype))
    tiny = torch.finfo(m.dtype).tiny
    return {
        "spacing_rmspe": torch.sqrt(sse_s / sso_s.clamp_min(tiny)),
        "speed_rmspe": torch.sqrt(sse_v / sso_v.clamp_min(tiny)),
        "spacing_mse": sse_s / n.clamp_min(1),
        "speed_mse": sse_v / n.clamp_min(1),
        "collisions": collisions.round().long(),
        "periods": periods.round().long(),
        "collision_rate": collisions / periods.clamp_min(1),
    }
