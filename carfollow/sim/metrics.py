"""Every error measure the package reports, computed from a :class:`Rollout` in one place.

RMSPE follows Eq. 5 and 6 of the paper: pooled over every observation of the evaluated set,
``sqrt(sum (x_sim - x_obs)^2 / sum x_obs^2)``, not the mean of per-period errors.

Two rules the paper leaves open (docs/deviations.md):

* **t = 0 is left out** of both sums of every RMSPE (and of the inter-driver group sums): the
  simulation starts from the observed state, so the first sample's error is 0 by construction
  and counting its observation would only dilute the error of short periods. The squared-error
  sum the GA minimises (:func:`squared_error_sum`) is unchanged by this, its t = 0 term being 0.
* **An all-zero observation makes the RMSPE undefined**: a period (or set) whose observed speeds
  are all 0 after t = 0 has no denominator; its speed RMSPE is NaN (not ``inf`` or a huge value
  from a clamped denominator), a :class:`UndefinedMetricWarning` says how many, and summaries
  over drivers or periods count and leave them out (:mod:`carfollow.analysis.uncertainty`).
"""

from __future__ import annotations

import warnings

import torch

from .simulator import Rollout

METRICS = ("spacing_rmspe", "speed_rmspe", "spacing_mse", "speed_mse", "collision_rate", "collisions", "periods",
           "samples")


class UndefinedMetricWarning(RuntimeWarning):
    """An RMSPE whose observations are all zero (e.g. the speed of a period spent standing)."""


def after_start(mask: torch.Tensor) -> torch.Tensor:
    """``mask`` without its first time step (the last dimension): the samples an RMSPE scores."""
    out = mask.clone()
    out[..., 0] = False
    return out


def _ratio_root(num: torch.Tensor, den: torch.Tensor, what: str = "RMSPE",
                real: torch.Tensor | None = None) -> torch.Tensor:
    """``sqrt(num / den)``, NaN (with a warning) where ``den`` is 0: an undefined RMSPE.
    ``real`` (broadcastable to ``den``) marks the entries worth a warning (not padding)."""
    undefined = den <= 0
    if bool((undefined if real is None else undefined & real).any()):
        n = int((undefined if real is None else undefined & real).sum())
        warnings.warn(f"{n} {what} value(s) undefined (all observations zero): NaN, "
                      "left out of means", UndefinedMetricWarning, stacklevel=3)
    return torch.sqrt(num / torch.where(undefined, torch.nan, den))


def pooled_rmspe(sim: torch.Tensor, obs: torch.Tensor, mask: torch.Tensor, dims=(-2, -1),
                 what: str = "RMSPE", real: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 5/6: root of summed squared error over summed squared observation, on masked samples
    after t = 0 (the time dimension is the last); NaN where every such observation is 0 (with a
    warning naming ``what``, for the entries ``real`` marks, default all)."""
    m = after_start(mask).to(sim.dtype)
    num = ((sim - obs) ** 2 * m).sum(dim=dims)
    den = (obs ** 2 * m).sum(dim=dims)
    return _ratio_root(num, den, what, real)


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
    warn = real if per_period else None  # padding periods are undefined too, and nobody's concern
    out = {
        "spacing_rmspe": pooled_rmspe(rollout.spacing, obs.spacing, obs.mask, dims, "spacing RMSPE", warn),
        "speed_rmspe": pooled_rmspe(rollout.speed, obs.v_follower, obs.mask, dims, "speed RMSPE", warn),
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
    metrics = {k: v.cpu() for k, v in metrics.items()}  # one copy each from a GPU, not one per number
    return [{k: (int(v[i]) if k in ("collisions", "periods", "samples") else float(v[i])) for k, v in metrics.items()}
            for i in range(n)]


def evaluate_groups(rollout: Rollout, groups: torch.Tensor, n_groups: int) -> dict[str, torch.Tensor]:
    """Pooled metrics per group of periods, ``(M, G)``: e.g. one model on all drivers' periods,
    scored driver by driver (the inter-driver matrices). ``groups`` maps each period to 0..G-1."""
    obs = rollout.observed
    m = obs.mask.to(rollout.speed.dtype)
    M = rollout.speed.shape[0]

    def per_group(x: torch.Tensor) -> torch.Tensor:  # (M, P) -> (M, G)
        return torch.zeros(M, n_groups, dtype=x.dtype, device=x.device).index_add_(1, groups.to(x.device), x)

    m0 = after_start(obs.mask).to(rollout.speed.dtype)  # RMSPE sums leave out t = 0 (module docstring)
    sse_s = per_group(((rollout.spacing - obs.spacing) ** 2 * m0).sum(-1))
    sso_s = per_group((obs.spacing ** 2 * m0).sum(-1))
    sse_v = per_group(((rollout.speed - obs.v_follower) ** 2 * m0).sum(-1))
    sso_v = per_group((obs.v_follower ** 2 * m0).sum(-1))
    n = per_group(m.sum(-1))
    real = (obs.lengths > 0)
    collisions = per_group((rollout.collided & real).to(m.dtype))
    periods = per_group(real.to(m.dtype))
    return {
        "spacing_rmspe": _ratio_root(sse_s, sso_s, "spacing RMSPE"),
        "speed_rmspe": _ratio_root(sse_v, sso_v, "speed RMSPE"),
        "spacing_mse": sse_s / n.clamp_min(1),
        "speed_mse": sse_v / n.clamp_min(1),
        "collisions": collisions.round().long(),
        "periods": periods.round().long(),
        "collision_rate": collisions / periods.clamp_min(1),
    }
