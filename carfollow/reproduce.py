"""Reproduce the paper end to end: calibrate, validate, compare, and write a report.

    python -m carfollow.reproduce                      # full paper scale (make reproduce)
    python -m carfollow.reproduce experiment=quick     # every stage, small (make reproduce-quick)
    python -m carfollow.reproduce data=ngsim_i80       # the same pipeline on NGSIM I-80

Stages (each skipped when its output exists, so an interrupted run picks up where it stopped;
what is derived from checkpoints, the inter-driver matrices and the adaptivity retrainings,
records a hash of them and is redone when a model was re-fitted since; every calibration job,
matrix and retraining also records the data's content hash and the code version, and is redone
when they changed, see :mod:`carfollow.fingerprint`):

1. data: generate the synthetic drivers if missing; Table 1, k-means styles, Figure 3;
2. calibrate: Hydra multirun sweeps of ``carfollow.train`` over models x drivers (DDPG agents of
   all drivers batched in one job), with the chosen launcher;
3. validate: intra-driver scores (from the jobs), inter-driver matrices, Table 4;
   floors: the reference rows (zero acceleration; on synthetic data the generator's own law,
   with and without its reaction delay, noise off and the mean of seeded noise draws); compare:
   per-driver (per-seed) values, bootstrap intervals (two-way over drivers for the inter-driver
   matrices) and the paired tests of every pair of models;
4. adapt: three drivers' DDPGvRT models retrained on two other drivers and on themselves;
5. report: figures/*.png, results.json and REPORT.md under ``reports/<profile>/``.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from . import __version__
from . import fingerprint as fp
from .analysis.comparison import comparison_stage
from .config import register_configs, reject_unknown_keys
from .data.dataset import Dataset
from .errors import ConfigError, JobRefused, full_errors, reported
from .ledger import Stages, exclusive, interrupt_on_signals, read_ledger, write_atomic
from .models import get_kind
from .models.checkpoint import content_hash, fit_key
from .models.registry import label, resolve
from .pipeline import adaptivity, cores, sweep, validation
from .pipeline.floors import floors_stage
from .pipeline.source import dataset_from_config
from .runtime import prepare_process, resolve_device
from .train import CONF_DIR, job_fingerprint

log = logging.getLogger("carfollow.reproduce")


def model_kind(model_name: str) -> str:
    """The kind of a model config: its YAML in conf/model/, or the ConfigStore node a kind
    registered (:attr:`~carfollow.models.ModelKind.configs`)."""
    path = Path(CONF_DIR) / "model" / f"{model_name}.yaml"
    if path.exists():
        return OmegaConf.load(path).get("kind") or model_name
    return str(_compose_train([f"model={model_name}"]).model.kind)


def describe_stage(ds: Dataset, out: Path) -> dict:
    from . import stats

    styles = stats.kmeans_styles(ds)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    stats.figure3(ds, styles, figures / "fig3_speed_gap.png")
    truth = stats.true_styles(Path(ds.source)) if ds.source else None
    result = {"n_drivers": len(ds.drivers), "n_periods": len(ds), "minutes": ds.minutes,
              "table1": stats.table1(ds, styles), "styles": styles}
    if truth:
        result["ari"] = stats.adjusted_rand(styles, truth)
    return result


#: Launchers whose jobs run elsewhere (a cluster): every sweep is submitted at once.
CLUSTER_LAUNCHERS = ("slurm", "submitit_local")


def calibrate_stage(cfg: DictConfig, ds: Dataset, runs: Path) -> dict:
    """Sweeps of calibration jobs: the kinds fitted per driver (one job per driver and seed) and
    the kinds that batch all drivers in one job (``driver=all``, or blocks of ``drivers_per_job``
    drivers; DDPG, NNa and RNN also batch the seeds, ``seeds=[...]``, unless ``seed_jobs``);
    seed-free kinds (Loess) run for the first seed only and serve every seed. Each sweep spans
    several models. With a cluster launcher the sweeps are submitted together, so IDM's jobs run
    beside DDPG's; with the local one they run side by side too, their jobs sharing the launcher's
    ``n_jobs`` cores (:mod:`carfollow.pipeline.cores`: the first sweep's jobs first); with
    ``basic`` they run one after the other.
    Returns sweep.collect()'s dict with every seed of ``cfg.seeds`` under ``per_seed``."""
    seeds = [int(s) for s in cfg.seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds={seeds}: give at least one seed, each once")
    per_job = int(cfg.drivers_per_job)
    if per_job < 0:
        raise ConfigError(f"drivers_per_job={per_job}: give 0 (no split) or a number of drivers")
    n_blocks = -(-len(ds.drivers) // per_job) if per_job else 1
    sweeps: dict[tuple, list[str]] = {}  # (per driver, seeds, together) -> models
    for m in cfg.models:
        kind = get_kind(model_kind(m))
        own = tuple(seeds) if kind.uses_seed else (seeds[0],)
        together = kind.fit_many is not None and not cfg.seed_jobs and len(own) > 1
        sweeps.setdefault((kind.kind in cfg.job_per_driver, own, together), []).append(m)
    jobs, commands, starts = [], [], []  # starts: jobs a sweep has to run, beside its command
    for (per_driver, own, together), models in sweeps.items():
        drivers = ds.drivers if per_driver else ["all"]
        split = 0 if per_driver or n_blocks < 2 else per_job
        pending = [sweep.Job(m, d, own if together else (s,), per_job=split, block=b) for m in models for d in drivers
                   for s in ((None,) if together else own) for b in (range(n_blocks) if split else (0,))]
        jobs += pending
        todo = [j for j in pending if not _job_current(cfg, j, runs)]
        if pending and not todo:
            log.info("calibrate %s: all %d job(s) finished before with these inputs; reusing", ",".join(models),
                     len(pending))
        if todo:
            # redo_changed: a job of other inputs (data, settings, code) is redone, a matching one reused
            commands.append(sweep.sweep_command(todo, cfg, runs, extra=["redo_changed=true"]))
            starts.append(len(todo))
    env = sweep.sweep_env(cfg.threads)
    if cfg.launcher in CLUSTER_LAUNCHERS:
        sweep.run_in_groups(commands, env)
    elif cfg.launcher == "local" and len(commands) > 1:
        # side by side, every job taking one of the launcher's n_jobs cores, the first sweep's jobs
        # first: a core that a long job of one sweep leaves idle goes to the next sweep's jobs
        n = local_cores(cfg)
        cores.expect(runs / ".cores", [min(n, k) for k in starts])
        sweep.run_in_groups([cmd + cores.overrides(runs / ".cores", n, priority=i) for i, cmd in enumerate(commands)],
                            env)
    else:
        for cmd in commands:
            sweep.run_in_groups([cmd], env)
    fitted = sweep.collect(jobs, runs, cfg.data.name)
    for entry in fitted.values():
        have = entry["per_seed"]
        first = have[min(have, key=seeds.index)]
        # a seed-free fit (one job, the first seed) is every seed's
        entry["per_seed"] = {s: have.get(s, first) for s in seeds}
        entry["drivers"], entry["checkpoints"] = entry["per_seed"][seeds[0]]["drivers"], \
            entry["per_seed"][seeds[0]]["checkpoints"]
    return fitted


def local_cores(cfg: DictConfig) -> int:
    """The jobs the local (joblib) launcher runs at once: its ``n_jobs`` as Hydra composes it for
    the sweeps (conf/hydra/launcher/local.yaml with the ``hydra.launcher`` keys of
    ``launcher_args``); joblib's -1 (or -k) means all cores (all but k-1)."""
    launcher = [a for a in cfg.launcher_args if a.lstrip("+~").startswith("hydra.launcher.")]
    n = int(_compose("train", ["hydra/launcher=local", *launcher], hydra_config=True).hydra.launcher.n_jobs)
    return max(1, n if n > 0 else (os.cpu_count() or 1) + 1 + n)


def _job_current(cfg: DictConfig, job: sweep.Job, runs: Path) -> bool:
    """Whether the job finished with the inputs it would have now (its recorded fingerprint
    matches the one of the config the sweep would give it)."""
    path = job.folder(runs, cfg.data.name) / "metrics.json"
    if not path.exists():
        return False
    edited = fp.edited_metrics(path.parent)
    if edited:
        log.warning("%s: %s; the job is redone", path.parent, edited)
        return False
    changed = fp.changes(read_ledger(path, {}).get("fingerprint"), job_fingerprint(_compose_train(job.overrides(cfg))))
    if changed:
        log.info("%s: computed from other inputs, to redo (%s)", path.parent, "; ".join(changed))
    return not changed


def _compose(config_name: str, overrides: list[str], hydra_config: bool = False) -> DictConfig:
    """The config ``config_name`` (``train``, ``reproduce``) composed from ``overrides``, inside or
    outside a Hydra app; with ``hydra_config``, the ``hydra`` node too (the launcher's settings)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return compose(config_name=config_name, overrides=overrides, return_hydra_config=hydra_config)
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name=config_name, overrides=overrides, return_hydra_config=hydra_config)


def _compose_train(overrides: list[str]) -> DictConfig:
    """The config ``carfollow.train`` composes from ``overrides``."""
    return _compose("train", overrides)


def what_ran(cfg: DictConfig, ds: Dataset, adaptivity_ran: bool = True) -> dict:
    """What the run's jobs ran, from the resolved configuration: the data's size and split, the
    seeds, and each model's settings as its calibration jobs compose them (the model config with
    the profile's ``overrides`` laid over it), for the report's first lines."""
    from .train import model_node

    models = {}
    for m in cfg.models:
        job = _compose_train([*sweep.profile_overrides(cfg), f"model={m}", sweep.kind_overrides(cfg.overrides),
                              *sweep.data_overrides(cfg.data)])
        node = model_node(job)
        models[m] = {"kind": str(node.kind), "settings": OmegaConf.to_container(node, resolve=True)}
    cal = len(ds.select(split="calibration").periods)
    out = {"data": {"drivers": len(ds.drivers), "periods": len(ds), "calibration": cal, "validation": len(ds) - cal},
           "seeds": [int(s) for s in cfg.seeds], "selection_holdout": float(cfg.selection_holdout), "models": models,
           "adaptivity": None}
    if adaptivity_ran:
        out["adaptivity"] = {"model": cfg.adaptivity.model, "model_label": label(cfg.adaptivity.model),
                             "n_drivers": int(cfg.adaptivity.n_drivers), "episodes": int(cfg.adaptivity.episodes)}
    return out


def validate_stage(ds: Dataset, fitted: dict, out: Path, styles: dict[str, str]) -> dict:
    """Per model and seed: intra-driver scores (from the jobs), inter-driver matrices, Table 4,
    DDPG selection rules. The model's top-level keys are its first seed's; ``per_seed`` holds
    every seed's (``{"<seed>": {intra, calibration, checkpoints, diagnostics, inter, selection}}``)."""
    cache = out / "stages"
    cache.mkdir(parents=True, exist_ok=True)
    results = {}
    data = fp.data_digest(ds.source)
    for model, entry in fitted.items():
        # the code that computes the inter-driver matrices: the validation module and the kind it loads
        inputs = data + " " + fp.code_version(["carfollow.pipeline.validation", *get_kind(entry["kind"]).modules])
        per_seed, by_checkpoints = {}, {}
        for seed, one in entry["per_seed"].items():
            key = fit_key(one["checkpoints"])
            if key not in by_checkpoints:  # a seed-free fit serves every seed: scored once
                name = f"inter-{model}.npz" if not per_seed else f"inter-{model}-seed-{seed}.npz"
                by_checkpoints[key] = _validate_one(ds, entry["kind"], one, cache / name, styles, inputs)
            per_seed[seed] = by_checkpoints[key]
        first = per_seed[next(iter(per_seed))]
        res = {"kind": entry["kind"], "fit_seconds": entry["fit_seconds"], **first,
               "per_seed": {str(s): {k: r[k] for k in (*PER_SEED_KEYS, *get_kind(entry["kind"]).extra_results) if k in r}
                            for s, r in per_seed.items()}}
        results[model] = res
    return results


#: What ``results["models"][m]["per_seed"][seed]`` holds (the contract the report's intervals read),
#: with the kind's :attr:`~carfollow.models.ModelKind.extra_results` (DDPG's ``selection``).
PER_SEED_KEYS = ("intra", "calibration", "checkpoints", "diagnostics", "inter")


def _validate_one(ds: Dataset, kind: str, entry: dict, path: Path, styles: dict[str, str], inputs: str) -> dict:
    """One seed of one model: what validate_stage reports for it (``inputs``: the data's and the
    code's fingerprint, part of the inter-driver matrices' key)."""
    drivers = ds.drivers
    # the models, the data they are scored on, and the code that scores them
    key = content_hash(entry["checkpoints"][d] for d in drivers) + " " + inputs if len(drivers) > 1 else ""
    inter = None
    if path.exists() and key:
        inter = dict(np.load(path))
        if str(inter.pop("checkpoints", "")) != key:
            log.info("%s does not record these checkpoints, data and code (re-fitted since, other data, "
                     "or another version): recomputing", path)
            inter = None
    if inter is None and key:
        log.info("inter-driver validation of %s over %d x %d drivers", path.stem, len(drivers), len(drivers))
        inter = validation.inter_driver(ds, entry["checkpoints"], drivers)
        np.savez(path, checkpoints=np.array(key), **inter)
    per_driver = entry["drivers"]
    res = {
        "intra": {d: per_driver[d]["validation"] for d in drivers if d in per_driver},
        "calibration": {d: per_driver[d]["calibration"] for d in drivers if d in per_driver},
        "intra_mean": {},
        "checkpoints": entry["checkpoints"],
        "diagnostics": entry.get("diagnostics", {}),
    }
    for metric in ("spacing_rmspe", "speed_rmspe"):
        mean, std = validation.intra_summary(per_driver, metric)
        res["intra_mean"][metric] = {"mean": mean, "std": std}
    res["collisions"] = {"validation": int(sum(s["collisions"] for s in res["intra"].values())),
                         "validation_periods": int(sum(s["periods"] for s in res["intra"].values()))}
    if inter is not None:
        res["inter"] = {"drivers": drivers, "spacing_rmspe": inter["spacing_rmspe"].tolist(),
                        "speed_rmspe": inter["speed_rmspe"].tolist(),
                        "collisions": inter["collisions"].tolist()}
        res["inter_mean"] = {}
        for metric in ("spacing_rmspe", "speed_rmspe"):
            mean, std = validation.inter_summary(inter[metric])
            res["inter_mean"][metric] = {"mean": mean, "std": std}
        off = ~np.eye(len(drivers), dtype=bool)
        res["collisions"]["inter"] = int(inter["collisions"][off].sum())
        res["collisions"]["inter_periods"] = int(inter["periods"][off].sum())
        if len(set(styles.values())) == 2:
            res["table4"] = validation.table4(inter["spacing_rmspe"], drivers, styles)
    for key, ref in get_kind(kind).extra_results.items():
        res[key] = resolve(ref)(entry["checkpoints"])
    return res


def versions() -> dict[str, str]:
    import hydra as _hydra
    import pandas
    import pymoo
    import sklearn

    out = {"carfollow": __version__, "python": platform.python_version(), "torch": torch.__version__,
           "numpy": np.__version__, "pandas": pandas.__version__, "hydra": _hydra.__version__,
           "scikit-learn": sklearn.__version__, "pymoo": pymoo.__version__, "platform": platform.platform(),
           "cpus": str(torch.get_num_threads())}
    try:
        import skmisc

        out["scikit-misc"] = skmisc.__version__
    except Exception:  # noqa: BLE001 - optional in a report
        pass
    return out


def run(cfg: DictConfig, out: Path) -> dict:
    """The pipeline, callable without Hydra's app wrapper (the miniature test does so)."""
    with interrupt_on_signals():
        return _run(cfg, out)


#: Keys of the pipeline's config that cannot make its report another run's.
NOT_THE_RUN = ("paths", "threads", "progress", "launcher", "launcher_args", "overwrite", "description", "profile", "data.path",
               "data.report_suffix", "adaptivity.workers")
REPORT_FILES = ("REPORT.md", "results.json", "figures")


def _claim(cfg: DictConfig) -> dict:
    """What makes a report folder this run's: the pipeline's settings and the data's content (the
    code version is left out: a run resumed after an update is the same run; its jobs are redone
    where the code changed). Data not there yet (synthetic drivers to generate) hashes as none."""
    return fp.make(fp.settings(cfg, NOT_THE_RUN), fp.data_digest(Path(cfg.data.path).resolve()), code="")


def check_folder(cfg: DictConfig, out: Path) -> None:
    """Refuse a folder that holds the report of another run (other settings or data) unless
    ``overwrite=true``. Reads only: it runs before anything is written there (the pipeline calls
    it first, and ``python -m carfollow.reproduce`` before Hydra writes its ``.hydra/`` and log)."""
    present = [name for name in REPORT_FILES if (out / name).exists()]
    recorded, claim = read_ledger(out / "stages" / "run.json", None), _claim(cfg)
    if recorded and cfg.data.generate and not claim["data"]:
        # synthetic drivers not written yet (a carried run leaves them out): the pipeline writes
        # them from these settings before anything reads them, and every job's fingerprint holds
        # their hash, so data that came out otherwise refit the jobs instead of mixing with them
        claim["data"] = recorded.get("data")
    changed = fp.changes(recorded, claim) if present else []
    if changed and not cfg.overwrite:
        lines = "\n  ".join(changed)
        raise JobRefused(f"{out} holds the report of another run ({', '.join(present)}); what differs:\n  {lines}\n"
                         "Pass overwrite=true to replace it, or write elsewhere (paths.root=...).")
    if changed:
        log.warning("%s: overwriting the report of another run (overwrite=true)", out)


def claim_folder(cfg: DictConfig, out: Path) -> None:
    """Record this run as the folder's (after :func:`check_folder` let it in)."""
    record = out / "stages" / "run.json"
    record.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(record, json.dumps(_claim(cfg), indent=1))


#: Launchers whose jobs run on this machine (their device is checked here, before any work).
LOCAL_LAUNCHERS = ("local", "basic", "submitit_local")


def device_to_jobs(cfg: DictConfig) -> DictConfig:
    """``cfg`` with its ``device`` (when not the CPU) added to ``launcher_args`` as the train
    override ``device=<d>``: the launcher arguments are the further overrides of every calibration
    sweep and enter each job's fingerprint check (:func:`_job_current`), so the device reaches
    every calibration job, and a job fitted on another device is redone. Checked first: a device
    this machine lacks, when the jobs run here, is a ConfigError before any work."""
    resolve_device(cfg.device, "device", here=cfg.launcher in LOCAL_LAUNCHERS)
    named = [a for a in cfg.launcher_args if a.split("=", 1)[0].lstrip("+~") == "device"]
    if named:
        raise ConfigError(f"launcher_args holds {named}: set the calibration jobs' device with the key "
                          f"device=... (now device={cfg.device}), not in launcher_args")
    if torch.device(cfg.device).type == "cpu":
        return cfg
    return OmegaConf.merge(cfg, {"launcher_args": [*cfg.launcher_args, f"device={cfg.device}"]})


def check_kind_overrides(cfg: DictConfig) -> None:
    """A run's kind-wide settings (``overrides.<kind>``) skip the models of the kind that do not
    read them (:attr:`~carfollow.models.registry.ModelKind.unread`: DDPG models, TD3's
    ``policy_delay``); a setting that no model of the run reads would be ignored, so the run is
    refused. A kind with no model in the run is not checked (a profile's settings for the kinds
    a run of some of its models leaves out)."""
    from .train import model_node

    checked = {k: v for k, v in (cfg.overrides or {}).items() if v and get_kind(k).unread is not None}
    if not checked:
        return
    nodes = {m: model_node(_compose_train([*sweep.profile_overrides(cfg), f"model={m}",
                                           sweep.kind_overrides(cfg.overrides)])) for m in cfg.models}
    for kind_name, settings in checked.items():
        unread = get_kind(kind_name).unread
        mine = [m for m, node in nodes.items() if node.kind == kind_name]
        ignored = set(settings).intersection(*(set(unread(nodes[m])) for m in mine)) if mine else set()
        if ignored:
            raise ConfigError(f"overrides.{kind_name} sets {', '.join(sorted(ignored))}, which no model of "
                              f"models={list(cfg.models)} reads (its {kind_name} models {', '.join(mine)} do not): "
                              "add a model that reads it or drop the setting")


def _run(cfg: DictConfig, out: Path) -> dict:
    prepare_process(cfg.threads)
    reject_unknown_keys(cfg)
    check_kind_overrides(cfg)
    device_to_jobs(cfg)  # its check, before any work
    out = Path(out).resolve()
    check_folder(cfg, out)
    out.mkdir(parents=True, exist_ok=True)
    with exclusive(out / "stages" / "run"):
        return _stages(cfg, out)


def _stages(cfg: DictConfig, out: Path) -> dict:
    from .report import write_report

    runs = out / "runs"
    stages = Stages(out / "stages" / "timings.json")
    t_start = time.perf_counter()

    ds = stages.run("data", dataset_from_config, cfg.data)
    # every job reads exactly the same resolved data
    cfg = OmegaConf.merge(cfg, {"data": {"path": str(Path(cfg.data.path).resolve())}})
    cfg = device_to_jobs(cfg)  # the device travels to every calibration job as one more override
    claim_folder(cfg, out)
    described = stages.run("describe", describe_stage, ds, out)
    styles = described["styles"]
    fitted = stages.run("calibrate", calibrate_stage, cfg, ds, runs)
    models = stages.run("validate", validate_stage, ds, fitted, out, styles)
    first_seed = int(cfg.seeds[0]) if "seeds" in cfg else int(cfg.seed)  # the bootstrap's and the oracle's noise seed
    # a run that fits a kind standing for a reference row (zero) shows it once, as a model
    shown = {get_kind(m["kind"]).reference for m in models.values()}
    floors = stages.run("floors", floors_stage, ds, first_seed, zero="zero_acceleration" not in shown)
    comparison = stages.run("compare", comparison_stage, ds, models, floors, first_seed, styles)
    adapt = None
    if (cfg.adaptivity.model in fitted and get_kind(fitted[cfg.adaptivity.model]["kind"]).adaptive
            and len(ds.drivers) >= 3 and cfg.adaptivity.n_drivers > 0):
        # on the first seed's agents (fitted[...]["checkpoints"]), drawn and retrained with it
        adapt = stages.run("adapt", adaptivity.run_adaptivity, ds, fitted[cfg.adaptivity.model],
                           cfg.adaptivity, cfg.seeds[0], out / "stages" / "adaptivity", runs / "tensorboard-adaptivity",
                           threads=cfg.threads, progress=cfg.progress)
    results = {
        "profile": cfg.name, "description": cfg.description, "data": {
            "name": cfg.data.name, "source": ds.source, "n_drivers": described["n_drivers"],
            "n_periods": described["n_periods"], "minutes": described["minutes"]},
        "table1": described["table1"], "styles": styles, "ari": described.get("ari"),
        "seeds": [int(x) for x in cfg.seeds], "selection_holdout": float(cfg.selection_holdout),
        "ran": what_ran(cfg, ds, adaptivity_ran=adapt is not None),
        "models": models, "floors": floors, "comparison": comparison, "adaptivity": adapt,
        "config": OmegaConf.to_container(cfg, resolve=True), "versions": versions(),
    }
    stages.run("report", write_report, results, ds, out, cfg)
    stages.seconds["total"] = time.perf_counter() - t_start
    stages.save()
    results["timings"] = stages.seconds
    results["timings_all_invocations"] = stages.summary()
    write_atomic(out / "results.json", json.dumps(results, indent=2, default=_json_default))
    write_report(results, ds, out, cfg, figures=False)  # again, now with every stage's time
    log.info("report: %s  (TensorBoard: .venv/bin/tensorboard --logdir %s)", out / "REPORT.md", runs)
    return results


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


register_configs()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="reproduce")
def main(cfg: DictConfig) -> None:
    with reported():
        run(cfg, Path(HydraConfig.get().runtime.output_dir))


def check_folder_first(argv: list[str]) -> None:
    """:func:`check_folder` on the folder the command line names, before Hydra writes its
    ``.hydra/`` and ``reproduce.log`` into it. Command lines of Hydra's own (``--help``, ``-m``)
    and ones that do not compose are left to Hydra, which reports them."""
    if any(a.startswith("-") for a in argv):
        return
    try:
        cfg = _compose("reproduce", argv)
    except Exception:  # noqa: BLE001 - a bad override: Hydra's own error says it better
        return
    try:
        device_to_jobs(cfg)  # an unavailable device, before Hydra writes anything
        check_folder(cfg, Path(cfg.paths.root).resolve())
    except (JobRefused, ConfigError) as e:
        if full_errors():
            raise
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    check_folder_first(sys.argv[1:])
    main()
