"""The ``data`` config group as the pipeline's dataset: the synthetic drivers generated
(:mod:`data_synth`) when the group names them and they are missing, then loaded, pooled and
trimmed (:func:`carfollow.data.source.dataset_at`)."""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from ..data.dataset import Dataset
from ..data.source import dataset_at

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
    return dataset_at(data_path(cfg), cfg)
