"""Turn the ``data`` config group into a dataset once its file is there: load, pool and trim.

Generating the synthetic drivers first, when the group names them and they are missing, is the
pipeline's (:mod:`carfollow.pipeline.source`): the generator builds on the simulator, above
this layer."""

from __future__ import annotations

import logging
from pathlib import Path

from .adapters import load_dataset
from .dataset import Dataset
from .validate import ValidationOptions

log = logging.getLogger(__name__)


def trim(ds: Dataset, max_drivers: int = 0, max_periods: int = 0) -> Dataset:
    """The first ``max_drivers`` drivers, each with at most ``max_periods`` calibration periods
    and ``ceil(max_periods * 3 / 7)`` validation periods (the paper's 70/30 ratio)."""
    drivers = ds.drivers[:max_drivers] if max_drivers > 0 else ds.drivers
    keep, counts = [], {}
    n_val = -(-max_periods * 3 // 7) if max_periods > 0 else 0
    for p in ds.periods:
        if p.driver not in drivers:
            continue
        k = (p.driver, p.split)
        limit = max_periods if p.split == "calibration" else n_val
        if max_periods > 0 and counts.get(k, 0) >= limit:
            continue
        counts[k] = counts.get(k, 0) + 1
        keep.append(p)
    return Dataset(keep, name=ds.name, source=ds.source, dt=ds.dt, meta=dict(ds.meta))


def dataset_at(path: Path, cfg) -> Dataset:
    """The dataset at ``path`` as the ``data`` group ``cfg`` reads it (format, validation, split,
    pooling, trimming) and names it."""
    opts = ValidationOptions(resample=cfg.resample, check_units=cfg.check_units, consistency_tol=cfg.consistency_tol)
    ds = load_dataset(path, cfg.format, opts, split_seed=cfg.split_seed, calibration_fraction=cfg.calibration_fraction,
                      allow_pickle=cfg.allow_pickle)
    if cfg.pooled:
        ds = ds.pooled()
    ds = trim(ds, cfg.max_drivers, cfg.max_periods)
    ds.name = cfg.name
    return ds
