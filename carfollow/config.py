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

from .models.selection import DEFAULT_HOLDOUT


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
    episode_periods: int = 70
    """Calibration periods per DDPG episode for a driver holding more (the default of every DDPG
    model's ``periods_per_episode``, which ``model.periods_per_episode=N`` replaces): 70, the paper's
    episode, for periods about as long as the paper's. NGSIM I-80 sets 25, because its pairs are
    about three times as long as a paper-like period, so that an episode holds about as many steps
    as the paper's (docs/deviations.md item 30)."""
    allow_pickle: bool = False
    """Read ``.npy`` event files that hold pickled objects (object arrays of events, dicts of
    arrays; e.g. the TransFollower files). Unpickling can run code from the file (CVE-2019-6446;
    numpy's own default is false), so such files are refused with an error naming the file unless
    this opts in, for files you trust (each one is then logged). ``data=ngsim_transfollower``
    opts in for the shared TransFollower files."""


@dataclass
class TrainConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: Any = MISSING
    """The model group: one of ``conf/model/*.yaml``."""
    driver: str = "all"
    """Driver to calibrate: its id, its index in the dataset, or ``all`` (every driver, in one job;
    the default, so that a multi-driver file is never quietly reduced to its first driver). An
    exact id wins over an index; in a dataset with numeric ids a number is only ever an id."""
    drivers_per_job: int = 0
    """With ``driver=all``: fit only block ``driver_block`` of this many drivers (in the data's
    driver order), so that a batched kind's drivers can be split into several jobs, e.g. for a
    cluster (``python -m carfollow.train -m model=ddpg_v drivers_per_job=5 driver_block=0,1,2,3``;
    job folders ``driver-all-5x<block>``). Each driver's result is that of the unsplit job (DDPG:
    bitwise; NNa/RNN: to float rounding). 0: every driver in one job."""
    driver_block: int = 0
    """Which block of ``drivers_per_job`` drivers this job fits: 0 for the first."""
    seed: int = 0
    """Seed of every random stream of the job."""
    seeds: list[int] = field(default_factory=list)
    """Several seeds trained by this one job (DDPG: drivers x seeds agents in one lockstep trainer;
    NNa/RNN: one batch), each seed's results bitwise (NNa/RNN: to float rounding) those of a job
    with ``seed=<s>``; written to ``seed-<s>/`` below the job folder ``seeds-<a>-<b>...``. Empty
    (default): the single seed ``seed``."""
    selection_holdout: float = DEFAULT_HOLDOUT
    """The selection protocol: this share of every driver's calibration periods (the last ones in
    data order, at least one) is held out; every kind that selects or stops early (DDPG episode
    choice, NNa/RNN early stopping, IDM's best of several GA runs) trains on the rest and chooses
    on it, the validation periods never. 0: no slice (DDPG then needs model.selection=paper,
    calibration or last; NNa/RNN train exactly ``epochs``). See docs/deviations.md item 27."""
    threads: int = 1
    """torch intra-op threads (1 keeps parallel sweep jobs from oversubscribing the cores)."""
    device: str = "cpu"
    """Where the batched kinds train and simulate: ``cpu`` (default; every result bitwise as
    before the key existed) or ``cuda`` / ``cuda:N`` (DDPG lockstep trainer, NNa/RNN training,
    IDM's GA rollouts; Loess and zero stay on the CPU, and scoring for metrics.json always runs
    there). CUDA results are not bitwise the CPU's (docs/performance.md "GPU" says how close), so
    the device is part of the job's fingerprint. An unavailable device is an error before any work."""
    force: bool = False
    """Redo a job whose results already exist."""
    redo_changed: bool = False
    """Redo, instead of refusing, a job whose folder holds results (or an interrupted run) computed
    from other settings, data or code; a job whose inputs match is reused either way
    (``carfollow.reproduce`` sets it)."""
    progress: bool = True
    """Show progress bars. Long stages (a DDPG episode, a GA, NNa/RNN training) also log their
    progress (done, rate, ETA) at most every 30 s whatever this says (:mod:`carfollow.progress`)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Per-kind settings laid over the model config, e.g. ``++overrides={ddpg:{episodes:8},idm:{runs:3}}``
    (``++``: Hydra replaces a mapping given whole only so)
    (the same key as the reproduce profiles', which hand theirs to every job): lets one sweep over
    several model kinds carry kind-specific settings. Unknown keys are errors."""
    # A job composes the same ``experiment`` group as the pipeline (``python -m carfollow.train
    # experiment=quick model=ddpg_v``): it takes the profile's data, per-kind ``overrides``, seeds and
    # progress; the keys below are the profile's settings of the pipeline, carried and not used.
    profile: str = ""
    """The experiment profile composed (conf/experiment/<profile>.yaml sets it), or empty."""
    name: str = ""
    """The profile's name (the pipeline's report folder); not read by a job."""
    description: str = ""
    """The profile's description; not read by a job."""
    models: list[str] = field(default_factory=list)
    """The profile's models; a job fits ``model``."""
    job_per_driver: list[str] = field(default_factory=list)
    """The profile's per-driver kinds; a job fits ``driver``."""
    launcher: str = ""
    """The profile's launcher of the sweeps; a job's is ``hydra/launcher``."""
    launcher_args: list[str] = field(default_factory=list)
    """The profile's further sweep overrides; not read by a job."""
    seed_jobs: bool = False
    """The profile's seed packing; a job trains ``seed`` or ``seeds``."""
    adaptivity: dict[str, Any] = field(default_factory=dict)
    """The profile's adaptivity stage; not read by a job."""
    overwrite: bool = False
    """The profile's report-folder setting; not read by a job."""
    figure6_model: str = ""
    """The profile's model of Figure 6; not read by a job."""


def default_models() -> list[str]:
    """The model configs the paper's run fits: every kind's :attr:`~carfollow.models.ModelKind.models`,
    in kind order (ddpg_s, ddpg_v, ddpg_vrt, ddpg_srt, idm, rnn, loess, nna, nna_rt)."""
    from .models import all_kinds

    return [m for kind in all_kinds() for m in kind.models]


def per_driver_kinds() -> list[str]:
    """The kinds fitted one job per driver: those not :attr:`~carfollow.models.ModelKind.batched`."""
    from .models import all_kinds

    return [kind.kind for kind in all_kinds() if not kind.batched]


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
    profile: str = ""
    """The experiment file of the profile (conf/experiment/<profile>.yaml sets it to its own name):
    every calibration job composes ``experiment=<profile>`` too; empty: the jobs get every setting
    as an override."""
    description: str = "The paper's scale: 20 drivers x 100 periods, 60 episodes, GA 300 x 300 x 12."
    """What the profile runs, printed at the top of the report."""
    paths: PathsConfig = field(default_factory=PathsConfig)
    data: DataConfig = field(default_factory=DataConfig)
    models: list[str] = field(default_factory=default_models)
    """Model configs (conf/model/*.yaml) to calibrate and compare."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Model settings per kind for every calibration job, e.g. ``{ddpg: {episodes: 8}}`` (passed
    to every ``carfollow.train`` job as its own ``overrides``, one typed Hydra mapping)."""
    job_per_driver: list[str] = field(default_factory=per_driver_kinds)
    """Kinds swept as one job per driver (the others train all drivers batched, ``driver=all``);
    by default the kinds that declare ``batched=False`` (IDM, Loess)."""
    launcher: str = "local"
    """Hydra launcher of the calibration sweeps: local (joblib), basic, submitit_local, slurm."""
    launcher_args: list[str] = field(default_factory=list)
    """Further overrides for the calibration sweeps, e.g. ``[hydra.launcher.partition=cpu]``."""
    threads: int = 1
    """torch threads per calibration job."""
    device: str = "cpu"
    """``device`` of every calibration job (``TrainConfig.device``): ``cpu`` or ``cuda`` / ``cuda:N``,
    checked before any work."""
    seeds: list[int] = field(default_factory=lambda: [0])
    """Seeds every seeded model is calibrated with (``make reproduce SEEDS=3`` = ``[0, 1, 2]``); the
    first seed's models feed the adaptivity experiment and the report's single-seed keys.
    Seed-free fits (Loess) run once and serve every seed."""
    drivers_per_job: int = 0
    """Split every batched kind's drivers (DDPG, NNa, NNaRT, RNN: ``driver=all``) into jobs of at most
    this many drivers (``driver-all-<n>x<block>/``), e.g. 1 or 5 on a cluster, where the jobs run side
    by side and the wall time falls to that of the longest job (docs/slurm.md: the makespan table).
    Each driver's result is the unsplit run's. 0 (default): one job per model, the best on one
    machine, where the lockstep trainer batches all drivers."""
    seed_jobs: bool = False
    """One calibration job per seed also for the kinds that batch seeds in one process (DDPG, NNa,
    RNN): for a cluster launcher (``launcher=slurm``), where separate jobs run in parallel."""
    selection_holdout: float = DEFAULT_HOLDOUT
    """Share of each driver's calibration periods held out as the one selection slice of every
    kind (passed to every job as ``selection_holdout``; see ``TrainConfig.selection_holdout``)."""
    adaptivity: AdaptivityConfig = field(default_factory=AdaptivityConfig)
    figure6_model: str = "ddpg_s"
    """Model whose training curves make Figure 6; when it did not run (``models=[...]``), the first
    DDPG variant that ran (none: no Figure 6)."""
    figure8_models: list[str] = field(default_factory=lambda: ["ddpg_vrt", "idm", "rnn"])
    """Models drawn against the observed trajectories in Figure 8 (those that ran; none of them:
    the first three models that ran)."""
    progress: bool = True
    """Progress bars in the calibration jobs (their log lines within long stages are written
    either way, at most every 30 s: :mod:`carfollow.progress`)."""
    overwrite: bool = False
    """Write into an output folder that holds the report of another run (other settings or
    data); without it such a folder is refused."""


def reject_unknown_keys(cfg, where: str = "") -> None:
    """Every key of a typed node must be a field of its schema. Hydra's ``+key=value`` adds keys
    even to typed nodes, where they would be silently ignored (``+model.foo=1``)."""
    import dataclasses

    from omegaconf import DictConfig, OmegaConf

    schema = OmegaConf.get_type(cfg)
    if dataclasses.is_dataclass(schema):
        known = {f.name for f in dataclasses.fields(schema)}
        unknown = [f"{where}{k}" for k in cfg.keys() if k not in known]
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}: not settings of {schema.__name__} "
                             f"(known: {sorted(known)})")
    for k in cfg.keys():
        child = cfg._get_node(k)
        if isinstance(child, DictConfig) and not child._is_missing() and not child._is_none():
            reject_unknown_keys(child, f"{where}{k}.")


@dataclass
class StringStabilityConfig:
    speeds: list[float] = field(default_factory=lambda: [5.0, 10.0, 15.0, 20.0])
    """Equilibrium speeds tested, m/s."""
    n_vehicles: int = 10
    """Followers in the braking-pulse platoon (at least 10)."""
    warmup: float = 60.0
    """Seconds at the equilibrium speed before the perturbation (the platoon settles)."""
    duration: float = 240.0
    """Seconds simulated after the warm-up (braking pulse)."""
    pulse_decel: float = 0.5
    """Braking pulse: the leader brakes at this rate (m/s^2) ..."""
    pulse_seconds: float = 2.0
    """... for this long, then accelerates back at the same rate (a dip of decel x seconds m/s)."""
    band: list[float] = field(default_factory=lambda: [10.0, 600.0])
    """Frequency sweep: shortest and longest period, s (car-following instability lives in this band)."""
    band_points: int = 17
    """Log-spaced periods of the sweep (rounded to whole time steps)."""
    sine_amplitude: float = 0.01
    """Sweep: the leader's speed amplitude, m/s; small, so the gain is the linear one (docs/traffic.md)."""
    settle: float = 300.0
    """Sweep: seconds after the sinusoid starts before its gain is measured (the transient decays)."""
    cycles: int = 2
    """Sweep: whole periods of the longest period measured after ``settle`` (shorter ones get more)."""
    tolerance: float = 1e-6
    """Unstable when the sweep's peak gain exceeds 1 + tolerance (its measured error is below 4e-8
    wherever the gain is near 1: docs/traffic.md)."""


@dataclass
class RingConfig:
    vehicles: int = 22
    """Vehicles on the ring (Sugiyama et al. 2008: 22)."""
    length: float = 230.0
    """Circumference, m (Sugiyama et al. 2008: 230)."""
    vehicle_length: float = 5.0
    """Every vehicle's length, m: gap = position difference - length (docs/traffic.md)."""
    duration: float = 600.0
    """Simulated seconds."""
    transient: float = 300.0
    """Seconds left out of the wave measures (amplitude, wave speed, flow)."""
    kick: float = 1.0
    """Initial perturbation: vehicle 0 starts this many metres ahead of its uniform slot."""
    threshold: float = 0.5
    """Stop-and-go waves have formed when the speed standard deviation exceeds this, m/s."""


@dataclass
class MixConfig:
    model: str = "idm"
    """Model (a name of the report's results.json) whose calibrated drivers make the mix."""
    shares: list[float] = field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 1.0])
    """Shares of aggressive drivers (k-means styles); the others are conservative."""
    densities: list[float] = field(default_factory=lambda: [20.0, 40.0, 60.0, 80.0, 95.65, 110.0, 130.0])
    """Ring densities, veh/km (the ring length is vehicles / density; 95.65 is Sugiyama's 22 on 230 m)."""
    draws: int = 4
    """Rings drawn per (share, density)."""


@dataclass
class PlatoonReplayConfig:
    enabled: bool = True
    """Replay platoons of consecutive observed followers (needs every platoon driver's model)."""
    path: str = "${paths.data}/platoons-d${data.synth.drivers}-s${data.synth.seed}"
    """Dataset with the platoon columns (docs/data.md); generated there when missing and ``generate``."""
    generate: bool = True
    """Generate synthetic platoons of the ``data.synth`` drivers (same seed: the same drivers) when missing."""
    runs: int = 10
    """Generated platoon runs (each gives every driver one period)."""
    seconds: float = 120.0
    """Length of a generated run, s."""
    split: str = "validation"
    """Which platoons to replay: ``calibration``, ``validation`` or ``all``."""
    real: str = "../shared/data/ngsim_i80"
    """NGSIM I-80 pairs whose chains (a pair's leader is another's follower) are replayed as real
    platoons beside the synthetic ones; skipped when the folder is absent (empty: never)."""
    real_min_seconds: float = 10.0
    """A chain is replayed over the window all its pairs cover, when at least this long, s."""


@dataclass
class TrafficConfig:
    paths: PathsConfig = field(default_factory=PathsConfig)
    data: DataConfig = field(default_factory=DataConfig)
    """The calibrated drivers' data (its styles make the traffic mix when the report has none);
    with a report, its results.json's data settings are used instead."""
    report: str = "reports/quick"
    """Folder of a finished reproduce run (its results.json lists the checkpoints per model and
    driver); TRAFFIC.md and figures/traffic_*.png are written there. Without results.json it is
    only the output folder, and ``checkpoints`` must name the models."""
    checkpoints: list[str] = field(default_factory=list)
    """More checkpoints (any ``load_policy`` file): each ``path`` or ``model=path``; the driver is
    the file's stem, the model its checkpoint's model name (or kind) unless given."""
    models: list[str] = field(default_factory=list)
    """Models to run (empty: every model found)."""
    max_drivers: int = 0
    """At most this many drivers per model (0: all)."""
    string_stability: StringStabilityConfig = field(default_factory=StringStabilityConfig)
    ring: RingConfig = field(default_factory=RingConfig)
    mix: MixConfig = field(default_factory=MixConfig)
    platoon: PlatoonReplayConfig = field(default_factory=PlatoonReplayConfig)
    threads: int = 1
    """torch threads (the rollouts run in float64)."""
    seed: int = 0
    """Seed of the traffic mix draws."""
    progress: bool = True
    """Progress bars on the long rollouts."""


def driver_folder(driver, drivers_per_job=0, driver_block=0) -> str:
    """A job's folder name for its drivers: ``driver-<d>``, or ``driver-all-<n>x<block>`` for block
    ``driver_block`` of ``drivers_per_job`` drivers (the resolver ``${driver_folder:...}`` in
    conf/train.yaml)."""
    n = int(drivers_per_job or 0)
    return f"driver-{driver}" if n <= 0 else f"driver-{driver}-{n}x{int(driver_block)}"


def seed_folder(seed, seeds=()) -> str:
    """A job's folder name for its seeds: ``seed-<s>`` for one, ``seeds-<a>-<b>...`` for several
    (the resolver ``${seed_folder:${seed},${seeds}}`` in conf/train.yaml)."""
    seeds = [int(s) for s in (seeds or [seed])]
    return f"seed-{seeds[0]}" if len(seeds) == 1 else "seeds-" + "-".join(map(str, seeds))


def custom_data_name(path: str) -> str:
    """``custom-<file stem>-<8 hex digits of the resolved path's hash>``: the default ``data.name``
    of ``data=custom``, so that two files never share an output or report folder."""
    if not str(path or "").strip():  # no file given: data_path() says which key is missing
        return "custom"
    resolved = Path(path).expanduser().resolve()
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in resolved.stem) or "data"
    return f"custom-{stem}-{hashlib.sha256(str(resolved).encode()).hexdigest()[:8]}"


def register_configs() -> ConfigStore:
    """Store the schemas: ``train_schema``, ``data/schema`` and ``model/<kind>_schema``; register
    the ``carfollow.data_name`` resolver (conf/data/custom.yaml)."""
    from .models import KINDS, load_all

    load_all()
    OmegaConf.register_new_resolver("seed_folder", seed_folder, replace=True)
    OmegaConf.register_new_resolver("driver_folder", driver_folder, replace=True)
    if not OmegaConf.has_resolver("carfollow.data_name"):
        OmegaConf.register_new_resolver("carfollow.data_name", custom_data_name)
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(name="reproduce_schema", node=ReproduceConfig)
    cs.store(name="traffic_schema", node=TrafficConfig)
    cs.store(group="data", name="schema", node=DataConfig)
    for kind in KINDS.values():
        cs.store(group="model", name=f"{kind.kind}_schema", node=kind.config)
        for name, settings in kind.configs.items():  # a kind of another package: its model configs
            cs.store(group="model", name=name, node=OmegaConf.merge(OmegaConf.structured(kind.config),
                                                                    {"kind": kind.kind, "name": name, **settings}))
    return cs
