"""Intra- and inter-driver validation (section 5.1) and Table 4, from saved checkpoints."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from ..data.dataset import Dataset, PeriodBatch
from ..models import load_policy
from ..sim.metrics import evaluate_groups
from ..sim.simulator import simulate

log = logging.getLogger(__name__)


def inter_driver(ds: Dataset, checkpoints: dict[str, str], drivers: list[str]) -> dict[str, np.ndarray]:
    """Matrices ``(D, D)``: row i is driver i's model on all periods of driver j (both splits).

    The diagonal (a model on its own driver's 100 periods, calibration included) is kept for
    completeness; inter-driver summaries exclude it.
    """
    periods = [p for p in ds.periods if p.driver in drivers]
    index = {d: k for k, d in enumerate(drivers)}
    groups = torch.as_tensor([index[p.driver] for p in periods], dtype=torch.long)
    order = torch.argsort(torch.as_tensor([len(p) for p in periods]))  # similar lengths together
    periods = [periods[int(i)] for i in order]
    groups = groups[order]
    batch = PeriodBatch.from_periods(periods)
    D = len(drivers)
    keys = ("spacing_rmspe", "speed_rmspe", "spacing_mse", "collisions", "periods")
    out = {k: np.zeros((D, D)) for k in keys}
    for i, d in enumerate(drivers):
        policy = load_policy(checkpoints[d])
        scores = evaluate_groups(simulate(policy, batch), groups, D)
        for k in keys:
            out[k][i] = scores[k][0].double().numpy()
    return out


def table4(matrix: np.ndarray, drivers: list[str], styles: dict[str, str]) -> dict[str, dict[str, float]]:
    """Mean inter-driver error by calibration style (rows) x validation style (columns), i != j."""
    labels = ("aggressive", "conservative")
    out: dict[str, dict[str, float]] = {}
    for a in labels:
        out[a] = {}
        for b in labels:
            vals = [matrix[i, j] for i, di in enumerate(drivers) for j, dj in enumerate(drivers)
                    if i != j and styles.get(di) == a and styles.get(dj) == b]
            out[a][b] = float(np.mean(vals)) if vals else float("nan")
    return out


def intra_summary(per_driver: dict[str, dict], metric: str) -> tuple[float, float]:
    """Mean and standard deviation over drivers of a validation metric; undefined (NaN) values,
    e.g. the speed RMSPE of a driver who never moves, are left out (carfollow/sim/metrics.py)."""
    vals = np.array([s["validation"][metric] for s in per_driver.values() if s.get("validation")], dtype=float)
    vals = vals[np.isfinite(vals)]
    if len(vals) == 0:
        return float("nan"), float("nan")
    return float(vals.mean()), float(vals.std(ddof=0))


def inter_summary(matrix: np.ndarray) -> tuple[float, float]:
    D = matrix.shape[0]
    if D < 2:
        return float("nan"), float("nan")
    vals = matrix[~np.eye(D, dtype=bool)]
    vals = vals[np.isfinite(vals)]
    if len(vals) == 0:
        return float("nan"), float("nan")
    return float(vals.mean()), float(vals.std(ddof=0))


def rollout_periods(checkpoint: str | Path, periods) -> dict[str, np.ndarray]:
    """One model's simulated speed and spacing on a few periods (for Figure 8)."""
    policy = load_policy(checkpoint)
    roll = simulate(policy, PeriodBatch.from_periods(list(periods)))
    return {"speed": roll.speed[0].numpy(), "spacing": roll.spacing[0].numpy(),
            "lengths": roll.observed.lengths[0].numpy()}
