"""Typed configuration: dataclass schemas registered in Hydra's ConfigStore.

The YAML files under ``conf/`` only pick values; the schemas here say which keys exist, so a
misspelt key (``model.gama=0.5``) is an error, not a silently ignored setting.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf


@dataclass
class PathsConfig:
    root: str = "runs"
    """Every output of the package goes below this folder (relative to where you launch)."""
    data: str = "${paths.root}/data"
    """Where generated datasets are cached."""


@dataclass
class SynthConfig:
    drivers: int = 20
    """Synthetic drivers to generate."""
    periods: int = 100
    """Car-following periods per driver."""
    calibration: int = 70
    """Of those, periods drawn for calibration (the rest validate)."""
    seed: int = 0
    """Generator seed."""


@dataclass
class DataConfig:
    name: str = "synthetic"
    """Label of the data source, used in output folder names."""
    path: str = "${paths.data}/synthetic-d${data.synth.drivers}-p${data.synth.periods}-s${data.synth.seed}"
    """Dataset file or folder (any supported format)."""
    format: str = "auto"
    """``auto``, ``native``, ``ngsim_i80`` or ``transfollower``."""
    generate: bool = False
    """Generate the synthetic drivers at ``path`` when it does not exist."""
    synth: SynthConfig = field(default_factory=SynthConfig)
    """Synthetic generator settings (used when ``generate`` is true)."""
    pooled: bool = False
    """Treat every period as one driver (data without repeated drivers, e.g. NGSIM pairs)."""
    max_drivers: int = 0
    """Keep only the first N drivers (0: all)."""
    max_periods: int = 0
    """Keep at most N calibration and N*3/7 validation periods per driver (0: all); for quick runs."""
    resample: bool = False
    """Resample periods whose time step is not 0.1 s instead of rejecting them."""
    check_units: bool = True
    """Reject data whose magnitudes look like feet read as metres."""
    consistency_tol: float = 1.0
    """Warn when spacing departs from integrated relative speed by more than this RMS (m)."""
    report_suffix: str = ""
    """Appended to the report folder name (``reports/<profile><suffix>``) for non-default data."""
    split_seed: int = 0
    """Seed of the random calibration/validation split of a file that carries none (docs/data.md)."""
    calibration_fraction: float = 0.7
    """Share of each driver's periods drawn for calibration when the file carries no split (a native
    table without a ``split`` column; of an event file's events when it is named neither
    ``val*`` nor ``test*``); the paper's 70/30."""
    allow_pickle: bool = True
    """Read ``.npy`` event files that hold pickled objects (object arrays of events, dicts of
    arrays; e.g. the TransFollower files). Unpickling can run code from the file: only for files
    you trust (each one is logged); false refuses them with an error naming the file."""


@dataclass
class TrainConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: Any = MISSING
    """The model group: one of ``conf/model/*.yaml``."""
    driver: str = "all"
    """Driver to calibrate: its id, its index in the dataset, or ``all`` (every driver, in one job;
    the default, so that a multi-driver file is never quietly reduced to its first driver)."""
    seed: int = 0
    """Seed of every random stream of the job."""
    threads: int = 1
    """torch intra-op threads (1 keeps parallel sweep jobs from oversubscribing the cores)."""
    force: bool = False
    """Redo a job whose results already exist."""
    progress: bool = True
    """Show progress bars."""
    tweaks: str = ""
    """Per-kind settings laid over the model config, as a YAML mapping, e.g.
    ``'{ddpg: {episodes: 8}, idm: {runs: 3}}'``: lets one sweep over several model kinds carry
    kind-specific settings (the reproduce profiles use it). Unknown keys are errors."""


DEFAULT_MODELS = ["ddpg_s", "ddpg_v", "ddpg_vrt", "ddpg_srt", "idm", "rnn", "loess", "nna", "nna_rt"]


@dataclass
class AdaptivityConfig:
    model: str = "ddpg_vrt"
    """Model whose pre-trained agents are retrained on other drivers (section 6.3)."""
    n_drivers: int = 3
    """Drivers picked (seeded) whose models are retrained on two others and on themselves."""
    episodes: int = 30
    """Retraining episodes (the paper's curves settle after about 8)."""
    workers: int = 2
    """Processes the retrainings are split over, each a batched trainer with ``threads`` torch
    threads (nothing else runs during this stage, so 2 uses both cores of a laptop). The split
    changes the wall time, not the curves."""


@dataclass
class ReproduceConfig:
    name: str = "full"
    """Profile name; the report goes to ``reports/<name><data.report_suffix>``."""
    description: str = "The paper's scale: 20 drivers x 100 periods, 60 episodes, GA 300 x 300 x 12."
    """What the profile runs, printed at the top of the report."""
    paths: PathsConfig = field(default_factory=PathsConfig)
    data: DataConfig = field(default_factory=DataConfig)
    models: list[str] = field(default_factory=lambda: list(DEFAULT_MODELS))
    """Model configs (conf/model/*.yaml) to calibrate and compare."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Model settings per kind for every calibration job, e.g. ``{ddpg: {episodes: 8}}`` (passed
    to ``carfollow.train`` as ``tweaks``)."""
    job_per_driver: list[str] = field(default_factory=lambda: ["idm", "loess"])
    """Kinds swept as one job per driver (the others train all drivers batched, ``driver=all``)."""
    launcher: str = "local"
    """Hydra launcher of the calibration sweeps: local (joblib), basic, submitit_local, slurm."""
    launcher_args: list[str] = field(default_factory=list)
    """Further overrides for the calibration sweeps, e.g. ``[hydra.launcher.partition=cpu]``."""
    threads: int = 1
    """torch threads per calibration job."""
    seed: int = 0
    """Seed of every job."""
    adaptivity: AdaptivityConfig = field(default_factory=AdaptivityConfig)
    figure6_model: str = "ddpg_s"
    """Model whose training curves make Figure 6."""
    figure8_models: list[str] = field(default_factory=lambda: ["ddpg_vrt", "idm", "rnn"])
    """Models drawn against the observed trajectories in Figure 8."""
    progress: bool = True
    """Progress bars in the calibration jobs."""


def custom_data_name(path: str) -> str:
    """``custom-<file stem>-<8 hex digits of the resolved path's hash>``: the default ``data.name``
    of ``data=custom``, so that two files never share an output or report folder."""
    resolved = Path(path).expanduser().resolve()
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in resolved.stem) or "data"
    return f"custom-{stem}-{hashlib.sha256(str(resolved).encode()).hexdigest()[:8]}"


def register_configs() -> ConfigStore:
    """Store the schemas: ``train_schema``, ``data/schema`` and ``model/<kind>_schema``; register
    the ``carfollow.data_name`` resolver (conf/data/custom.yaml)."""
    from .models import KINDS, load_all

    load_all()
    if not OmegaConf.has_resolver("carfollow.data_name"):
        OmegaConf.register_new_resolver("carfollow.data_name", custom_data_name)
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(name="reproduce_schema", node=ReproduceConfig)
    cs.store(group="data", name="schema", node=DataConfig)
    for kind in KINDS.values():
        cs.store(group="model", name=f"{kind.kind}_schema", node=kind.config)
    return cs
