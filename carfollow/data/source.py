"""Turn the ``data`` config group into a dataset: generate, load, pool and trim."""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from .adapters import load_dataset
from .dataset import Dataset
from .validate import ValidationOptions

log = logging.getLogger(__name__)


def ensure_synthetic(path: Path, drivers: int, periods: int, calibration: int, seed: int) -> Path:
    """Generate the synthetic drivers at ``path`` unless they are there already.

    Parallel sweep jobs may race to generate the same dataset: each writes to its own temporary
    folder and renames it into place; the loser discards its copy.
    """
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    from data_synth import GeneratorConfig, write

    log.info("generating synthetic drivers into %s", path)
    write(GeneratorConfig(drivers=drivers, periods=periods, calibration=calibration, seed=seed), tmp, force=True)
    try:
        os.rename(tmp, path)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not path.exists():
            raise
    return path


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


def data_path(cfg) -> Path:
    """The data the ``data`` group names, generated first when it is synthetic and missing.
    An unset ``data.path`` (``data=custom`` without one) is an error naming the key."""
    if not str(cfg.path or "").strip():
        raise ValueError(f"data.path is not set: data={cfg.name} needs the file or folder of your data, "
                         f"e.g. data={cfg.name} data.path=/path/to/dataset.parquet (docs/data.md)")
    path = Path(cfg.path)
    if cfg.generate:
        s = cfg.synth
        ensure_synthetic(path, s.drivers, s.periods, s.calibration, s.seed)
    return path


def dataset_from_config(cfg) -> Dataset:
    """``cfg`` is the ``data`` group (a :class:`carfollow.config.DataConfig` or DictConfig)."""
    path = data_path(cfg)
    opts = ValidationOptions(resample=cfg.resample, check_units=cfg.check_units, consistency_tol=cfg.consistency_tol)
    ds = load_dataset(path, cfg.format, opts, split_seed=cfg.split_seed, calibration_fraction=cfg.calibration_fraction,
                      allow_pickle=cfg.allow_pickle)
    if cfg.pooled:
        ds = ds.pooled()
    ds = trim(ds, cfg.max_drivers, cfg.max_periods)
    ds.name = cfg.name
    return ds
