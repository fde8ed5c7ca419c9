"""Simulate a policy on a set of periods and score it: the one path every report number takes."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..data.dataset import Dataset, Period, PeriodBatch
from .metrics import evaluate, summarize
from .simulator import Policy, Rollout, simulate


def _periods(data: Dataset | Sequence[Period]) -> list[Period]:
    return list(data.periods if isinstance(data, Dataset) else data)


def _on(batch: PeriodBatch, device) -> PeriodBatch:
    """The batch on ``device`` (None or the CPU: as it is, no copy)."""
    return batch if device is None or torch.device(device).type == "cpu" else batch.to(device=device)


def rollout_policy(policy: Policy, data: Dataset | Sequence[Period], dtype=torch.float32, device=None) -> Rollout:
    return simulate(policy, _on(PeriodBatch.from_periods(_periods(data), dtype=dtype), device), n_models=1)


def score_policy(policy: Policy, data: Dataset | Sequence[Period], dtype=torch.float32) -> dict[str, float]:
    """Pooled metrics (Eq. 5, 6, MSE, collisions) of one policy over all the given periods (on the
    CPU: the numbers of metrics.json do not depend on where a model was fitted)."""
    periods = _periods(data)
    if not periods:
        return {}
    return summarize(evaluate(rollout_policy(policy, periods, dtype)))[0]


def score_stacked(policy: Policy, groups: Sequence[Sequence[Period]], dtype=torch.float32,
                  device=None) -> list[dict[str, float]]:
    """M models at once, model ``m`` on its own periods ``groups[m]`` (e.g. each driver's validation
    set); ``device``: where the rollout runs (the policy's weights must be there; default the CPU)."""
    batch = _on(PeriodBatch.stack([list(g) for g in groups], dtype=dtype), device)
    return summarize(evaluate(simulate(policy, batch, n_models=len(groups))))
