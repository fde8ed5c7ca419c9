"""Calibrate one model kind on one driver (or all drivers) and score it.

    python -m carfollow.train model=ddpg_vrt driver=3
    python -m carfollow.train model=idm driver=all
    python -m carfollow.train -m model=ddpg_s,ddpg_v driver=0,1,2 seed=0,1 hydra/launcher=local
    python -m carfollow.train model=ddpg_v driver=all seeds=[0,1,2]   # 3 seeds in one process
    python -m carfollow.train model=ddpg_v device=cuda                # on a CUDA GPU
    python -m carfollow.train experiment=quick model=ddpg_v           # a job of the quick profile

A job composes the same ``experiment`` group as ``carfollow.reproduce`` (conf/experiment/*.yaml: the
profile's data, per-kind ``overrides``, seeds); the pipeline launches each job from
:meth:`carfollow.pipeline.sweep.Job.overrides`, which also feeds its check of a finished job.

Each job writes, under its Hydra output folder: ``models/<driver>.pt`` (checkpoints that load
with ``torch.load(weights_only=True)``), ``tb/`` (TensorBoard), ``metrics.json`` (calibration
and validation RMSPE, MSE and collisions per driver; ``slurm_job_id`` under SLURM) and ``config.yaml``. A job whose
``metrics.json`` exists is skipped unless ``force=true``; an interrupted one resumes from its
checkpoints. Both only when the job's fingerprint (settings, data content, code version; see
:mod:`carfollow.fingerprint`) matches the one recorded: otherwise the job refuses, naming what
changed (``force=true`` redoes it; ``redo_changed=true`` redoes changed jobs only). The folder is
locked while the job runs; SIGTERM/SIGHUP stop it like Ctrl-C (its fit time is recorded).
A job of several ``seeds`` (folder ``seeds-0-1-2``) writes each seed's ``models/``,
``tb/`` and ``metrics.json`` to ``seed-<s>/`` inside it, and a ``metrics.json`` of all of them.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from . import fingerprint
from .config import register_configs, reject_unknown_keys, seed_folder
from .data.dataset import Dataset
from .errors import ConfigError, reported
from .ledger import FitClock, exclusive, interrupt_on_signals, write_atomic
from .models import KINDS, FitTask, get_kind, load_checkpoint
from .models.checkpoint import check_owner
from .models.registry import policy_from
from .pipeline.source import data_path, dataset_from_config
from .runtime import ended_with_parent, prepare_process, resolve_device
from .sim.scoring import score_policy

log = logging.getLogger("carfollow.train")
CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


def resolve_drivers(ds: Dataset, driver: str) -> list[str]:
    """``all``, a driver id, or an index into the dataset's driver list."""
    driver = str(driver)
    if driver == "all":
        return ds.drivers
    if driver in ds.drivers:
        return [driver]
    numeric_ids = any(d.lstrip("-").isdigit() for d in ds.drivers)
    # with numeric ids an index would be ambiguous (ids 1, 2, 3: is driver=1 the id or the
    # second driver?), and a sweep over indexes would silently skip a driver: ids only
    if driver.isdigit() and not numeric_ids and int(driver) < len(ds.drivers):
        return [ds.drivers[int(driver)]]
    also = ("; the ids are numbers, so a number is read as an id, never as an index" if numeric_ids
            else f" (or an index 0..{len(ds.drivers) - 1}, or 'all')")
    if driver.startswith("-") and driver[1:].isdigit() and not numeric_ids:
        also += "; indexes count from 0, there are no negative ones"
    raise UnknownDriver(f"{ds.source}: no driver {driver!r}; drivers are {ds.drivers[:8]}"
                        f"{' ...' if len(ds.drivers) > 8 else ''}{also}")


def driver_block(drivers: list[str], cfg: DictConfig) -> list[str]:
    """Block ``driver_block`` of ``drivers_per_job`` drivers (``driver=all`` only), or all of them."""
    n, k = int(cfg.drivers_per_job), int(cfg.driver_block)
    if n <= 0:
        return drivers
    if str(cfg.driver) != "all":
        raise ConfigError(f"drivers_per_job={n} splits driver=all into blocks; driver={cfg.driver} names one driver")
    blocks = -(-len(drivers) // n)
    if not 0 <= k < blocks:
        raise ConfigError(f"driver_block={k}: {len(drivers)} drivers in blocks of {n} are blocks 0..{blocks - 1}")
    return drivers[k * n:(k + 1) * n]


class UnknownDriver(ConfigError, KeyError):
    """``driver=`` names no driver of the data (a KeyError, as a lookup that failed)."""

    __str__ = Exception.__str__  # KeyError's would quote the message


def model_node(cfg: DictConfig) -> DictConfig:
    """The model config with this kind's ``overrides`` (the run's per-kind settings) laid over it."""
    overrides = cfg.overrides or {}
    if cfg.model.kind not in overrides:
        return cfg.model
    # a merge detaches the node from the train config, where its interpolations (e.g. DDPG's
    # ``periods_per_episode: ${data.episode_periods}``) resolve: resolve them first
    node = OmegaConf.merge(cfg.model)
    for key in cfg.model:
        if OmegaConf.is_interpolation(cfg.model, key):
            node[key] = cfg.model[key]
    kind_wide = overrides[cfg.model.kind]
    merged = OmegaConf.merge(node, kind_wide)  # the typed node rejects unknown keys
    unread = get_kind(cfg.model.kind).unread
    skip = set(unread(merged)) & set(kind_wide) if unread else set()
    if skip:
        # a run's settings for some of the kind's models (``overrides.ddpg.policy_delay``, TD3's);
        # the others, whose config check may refuse them, train as configured (the pipeline checks
        # that some model reads them)
        merged = OmegaConf.merge(node, {k: v for k, v in kind_wide.items() if k not in skip})
    return merged


#: Keys of the train config that cannot change a job's results.
NOT_RESULTS = ("paths", "threads", "force", "redo_changed", "progress", "overrides", "data.path", "data.name",
               "data.report_suffix", "profile", "name", "description", "models", "job_per_driver", "launcher",
               "launcher_args", "seed_jobs", "adaptivity", "overwrite", "figure6_model")


def job_modules(kind: str) -> list[str]:
    """The modules whose import closure is the code a job of ``kind`` runs: this one (the job:
    data loading, scoring) and the kind's (:attr:`~carfollow.models.ModelKind.modules`)."""
    return ["carfollow.train", *get_kind(kind).modules]  # by name: under ``python -m`` this is __main__


def job_fingerprint(cfg: DictConfig, package: Path | None = None) -> dict:
    """What the job's results depend on: its settings (the model's with its kind's overrides), the data's
    content and the code of its kind (:func:`job_modules`; ``package``: the package folder to
    read it from, this one's by default). ``carfollow.reproduce`` computes it too, to know which
    jobs to launch."""
    own = fingerprint.settings(cfg, skip=NOT_RESULTS)
    own["model"] = fingerprint.settings(model_node(cfg))
    kind = str(cfg.model.kind)
    return fingerprint.make(own, fingerprint.data_digest(data_path(cfg.data)),
                            fingerprint.code(job_modules(kind), of=kind, root=package))


def score_checkpoints(ds: Dataset, payloads: dict[str, dict]) -> dict[str, dict]:
    """Each driver's checkpoint (loaded) scored on its calibration and validation periods."""
    scores = {}
    for driver, payload in payloads.items():
        policy = policy_from(payload)
        own = ds.select(driver)
        scores[driver] = {split: score_policy(policy, own.select(split=split))
                          for split in ("calibration", "validation")}
        if not own.select(split="validation").periods:
            log.warning("%s: driver %r has no validation periods: fitted, but not scored (its 'validation' "
                        "entry in metrics.json is empty)", ds.source, driver)
    return scores


def model_config(cfg: DictConfig):
    """The model's config dataclass and its kind, which must be the kind the schema is for:
    ``model=loess model.kind=idm`` would hand IDM's fitter Loess's settings."""
    model_cfg = OmegaConf.to_object(model_node(cfg))
    kind = get_kind(model_cfg.kind)
    if not isinstance(model_cfg, kind.config):
        schema_of = [k for k, v in KINDS.items() if isinstance(model_cfg, v.config)]
        raise ConfigError(f"model.kind={model_cfg.kind!r}, but model={model_cfg.name} holds the settings of kind "
                          f"{schema_of[0] if schema_of else type(model_cfg).__name__!r} ({type(model_cfg).__name__}); "
                          f"a kind's settings come from its own schema: choose a model config of kind "
                          f"{model_cfg.kind!r} (conf/model/*.yaml) instead of changing model.kind")
    return model_cfg, kind


def slurm_job_id(env=None) -> str | None:
    """The SLURM job this process runs in, as ``sacct`` names it (``<array job>_<task>`` for an
    array task, as the submitit launcher submits sweeps of several jobs), or None outside SLURM."""
    # read when called: under ``python -m carfollow.train`` this module is __main__, which
    # submitit pickles by value, a default argument with it (the submitting shell's environment)
    env = os.environ if env is None else env
    if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
        return f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    return env.get("SLURM_JOB_ID")


def job_seeds(cfg: DictConfig) -> list[int]:
    """The job's seeds: ``seeds`` when given, else ``[seed]``."""
    seeds = [int(s) for s in (cfg.get("seeds") or [cfg.seed])]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds={seeds}: a seed is listed twice")
    return seeds


def seed_dirs(out_dir: Path, seeds: list[int]) -> dict[int, Path]:
    """Where each seed's results go: the job folder itself for one seed, else ``seed-<s>/`` in it."""
    return {seeds[0]: out_dir} if len(seeds) == 1 else {s: out_dir / seed_folder(s) for s in seeds}


def run(cfg: DictConfig, out_dir: Path) -> dict:
    """The job, callable without Hydra's launcher (tests compose a config and call this). With
    several ``seeds`` it returns ``{"seeds": [...], "per_seed": {"<s>": <a one-seed result>}}``."""
    prepare_process(cfg.threads)
    reject_unknown_keys(cfg)
    resolve_device(cfg.device)  # an unavailable device fails here, before the folder is touched
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with exclusive(out_dir / "job"), interrupt_on_signals():
        return _run(cfg, out_dir)


def _run(cfg: DictConfig, out_dir: Path) -> dict:
    metrics_path = out_dir / "metrics.json"
    model_cfg, kind = model_config(cfg)  # before anything is written or read
    fp = job_fingerprint(cfg)
    force = bool(cfg.force) or fingerprint.changed_job(out_dir, fp, redo=cfg.redo_changed)
    if metrics_path.exists() and not force:
        log.info("%s exists: job finished before with these inputs, skipping (force=true to redo)", metrics_path)
        return json.loads(metrics_path.read_text())
    metrics_path.unlink(missing_ok=True)
    write_atomic(out_dir / "fingerprint.json", json.dumps(fp, indent=1))  # what a resume must match
    config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    (out_dir / "config.yaml").write_text(config_yaml)

    ds = dataset_from_config(cfg.data)
    drivers = driver_block(resolve_drivers(ds, cfg.driver), cfg)
    seeds = job_seeds(cfg)
    folders = seed_dirs(out_dir, seeds)
    cal, val = (ds.select(drivers, split=s) for s in ("calibration", "validation"))
    log.info("fitting %s (%s) on %d driver(s) of %s: %d calibration periods (%.0f min) to fit and select on; "
             "%d validation periods (%.0f min) held out for scoring", model_cfg.name, model_cfg.kind,
             len(drivers), ds.source, len(cal), cal.minutes, len(val), val.minutes)
    if len(seeds) > 1:
        log.info("... for each of the seeds %s", seeds)
    tasks = [FitTask(model=model_cfg, data=ds.select(drivers), drivers=drivers, seed=s, out_dir=folders[s],
                     log_dir=folders[s] / "tb", config_yaml=config_yaml, force=force, progress=cfg.progress,
                     selection_holdout=float(cfg.selection_holdout), job=fingerprint.key(fp),
                     device=str(resolve_device(cfg.device))) for s in seeds]
    clock_path = out_dir / "fit_time.json"
    if force:  # a fresh start: no resuming from, or reusing, the old run's checkpoints
        clock_path.unlink(missing_ok=True)
        for folder in {out_dir, *folders.values()}:
            for name in ("models", "train_state"):
                shutil.rmtree(folder / name, ignore_errors=True)
    with FitClock(clock_path) as clock:
        fitted = kind.fit_tasks(tasks, out_dir)
    fit_s = clock.this
    results = {}
    for s, task, checkpoints in zip(seeds, tasks, fitted):
        payloads = {d: load_checkpoint(p) for d, p in checkpoints.items()}  # each read once
        for d, payload in payloads.items():  # whatever a kind reused or wrote, it must be this job's
            check_owner(payload, task.owner(d), checkpoints[d])
        scores = score_checkpoints(ds, payloads)
        results[s] = {
            "model": model_cfg.name, "kind": model_cfg.kind, "data": cfg.data.name, "source": ds.source,
            "seed": s, "selection_holdout": float(cfg.selection_holdout),
            # a job of several seeds: each seed's share of the job's time
            "fit_seconds": fit_s / len(seeds),
            # with the invocations an interruption cut short (including work they lost)
            "fit_seconds_all": (clock.before + fit_s) / len(seeds), "invocations": clock.invocations,
            # both times are the whole job's, all its drivers together (batched kinds fit them at once),
            # shared out equally between the seeds of a job of several
            "fit_seconds_scope": "job" if len(seeds) == 1 else f"job / {len(seeds)} seeds", "fit_drivers": len(drivers),
            "checkpoints": {d: str(p) for d, p in checkpoints.items()},
            "drivers": scores,
            "slurm_job_id": slurm_job_id(),  # the job that finished it (None when not run by SLURM)
            "fingerprint": fp,
        }
        # what each fitter flagged about its fit (e.g. IDM parameters pinned at a bound)
        diagnostics = {d: p["diagnostics"] for d, p in payloads.items() if p.get("diagnostics")}
        if diagnostics:
            results[s]["diagnostics"] = diagnostics
        for d, sc in scores.items():
            v = sc["validation"]
            if v:
                log.info("%s %s seed %d: validation spacing RMSPE %.3f, speed RMSPE %.3f, collisions %d/%d",
                         model_cfg.name, d, s, v["spacing_rmspe"], v["speed_rmspe"], v["collisions"], v["periods"])
    if len(seeds) == 1:
        result = results[seeds[0]]
    else:
        for s, r in results.items():
            write_atomic(folders[s] / "metrics.json", json.dumps(r, indent=2))
        result = {"model": model_cfg.name, "kind": model_cfg.kind, "seeds": seeds,
                  "slurm_job_id": slurm_job_id(), "fingerprint": fp, "per_seed": {str(s): r for s, r in results.items()}}
    text = json.dumps(result, indent=2)
    # the hash first: metrics.json without it reads as edited; with it and no metrics.json, as interrupted
    write_atomic(out_dir / "fingerprint.json", json.dumps({**fp, "metrics_sha1": fingerprint.text_sha1(text)}, indent=1))
    write_atomic(metrics_path, text)  # written last: its presence means the job finished
    return result


register_configs()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    # a worker of the local launcher goes with the sweep that started it (kill -9 of the sweep)
    local_worker = multirun and "joblib" in str(hc.launcher.get("_target_", ""))
    with reported(multirun), ended_with_parent() if local_worker else contextlib.nullcontext():
        run(cfg, Path(hc.runtime.output_dir))


def check_device_first(argv: list[str]) -> None:
    """The ``device`` a single run's command line names, checked before Hydra writes the job
    folder's ``.hydra/`` (a multirun's jobs each check theirs in :func:`run`)."""
    if any(a.startswith("-") for a in argv) or not any(a.split("=", 1)[0] == "device" for a in argv):
        return
    from hydra import compose, initialize_config_dir

    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose(config_name="train", overrides=argv)
    except Exception:  # noqa: BLE001 - a bad override: Hydra's own error says it better
        return
    with reported():
        resolve_device(cfg.device)


if __name__ == "__main__":
    import sys

    check_device_first(sys.argv[1:])
    main()
