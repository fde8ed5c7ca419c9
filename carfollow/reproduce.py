"""Reproduce the paper end to end: calibrate, validate, compare, and write a report.

    python -m carfollow.reproduce                      # full paper scale (make reproduce)
    python -m carfollow.reproduce experiment=quick     # every stage, small (make reproduce-quick)
    python -m carfollow.reproduce data=ngsim_i80       # the same pipeline on NGSIM I-80

Stages (each skipped when its output exists, so an interrupted run picks up where it stopped;
what is derived from checkpoints, the inter-driver matrices and the adaptivity retrainings,
records a hash of them and is redone when a model was re-fitted since):

1. data: generate the synthetic drivers if missing; Table 1, k-means styles, Figure 3;
2. calibrate: Hydra multirun sweeps of ``carfollow.train`` over models x drivers (DDPG agents of
   all drivers batched in one job), with the chosen launcher;
3. validate: intra-driver scores (from the jobs), inter-driver matrices, Table 4;
   floors: the reference rows (zero acceleration; on synthetic data the generator's own law,
   with and without its reaction delay); compare: per-driver (per-seed) values, bootstrap
   intervals and the paired tests of DDPGvRT against every other model;
4. adapt: three drivers' DDPGvRT models retrained on two other drivers and on themselves;
5. report: figures/*.png, results.json and REPORT.md under ``reports/<profile>/``.
"""

from __future__ import annotations

import json
import logging
import platform
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from . import __version__
from .config import register_configs
from .data.dataset import Dataset
from .data.source import dataset_from_config
from .experiments import adaptivity, sweep, validation
from .experiments.comparison import comparison_stage
from .experiments.floors import floors_stage
from .ledger import Stages, interrupt_on_signals, write_atomic
from .models.checkpoint import fingerprint
from .runtime import prepare_process
from .train import CONF_DIR

log = logging.getLogger("carfollow.reproduce")


def model_kind(model_name: str) -> str:
    cfg = OmegaConf.load(Path(CONF_DIR) / "model" / f"{model_name}.yaml")
    return cfg.get("kind") or model_name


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


def calibrate_stage(cfg: DictConfig, ds: Dataset, runs: Path) -> dict:
    """Two sweeps: the kinds fitted per driver (one job each) and the kinds that batch all drivers
    in one job; each sweep spans several models. Returns sweep.collect()'s dict."""
    per_driver = [m for m in cfg.models if model_kind(m) in cfg.job_per_driver]
    batched = [m for m in cfg.models if m not in per_driver]
    jobs = []
    for models, drivers in ((batched, ["all"]), (per_driver, ds.drivers)):
        pending = [sweep.Job(m, d, cfg.seed) for m in models for d in drivers]
        jobs += pending
        todo = [j for j in pending if not (j.folder(runs, cfg.data.name) / "metrics.json").exists()]
        if pending and not todo:
            log.info("calibrate %s: all %d job(s) finished before; reusing", ",".join(models), len(pending))
        if todo:
            sweep.run_sweep(sorted({j.model for j in todo}, key=list(cfg.models).index),
                            sorted({j.driver for j in todo}, key=_natural), cfg.seed, runs, cfg.data,
                            cfg.launcher, cfg.overrides, cfg.threads, cfg.progress, extra=list(cfg.launcher_args))
    return sweep.collect(jobs, runs, cfg.data.name)


def _natural(s: str):
    return (0, int(s)) if s.isdigit() else (1, s)


def validate_stage(ds: Dataset, fitted: dict, out: Path, styles: dict[str, str]) -> dict:
    drivers = ds.drivers
    cache = out / "stages"
    cache.mkdir(parents=True, exist_ok=True)
    results = {}
    for model, entry in fitted.items():
        path = cache / f"inter-{model}.npz"
        key = fingerprint(entry["checkpoints"][d] for d in drivers) if len(drivers) > 1 else ""
        inter = None
        if path.exists() and key:
            inter = dict(np.load(path))
            if str(inter.pop("checkpoints", "")) != key:
                log.info("%s does not record these checkpoints (re-fitted since, or written by an older "
                         "version): recomputing", path)
                inter = None
        if inter is None and key:
            log.info("inter-driver validation of %s over %d x %d drivers", model, len(drivers), len(drivers))
            inter = validation.inter_driver(ds, entry["checkpoints"], drivers)
            np.savez(path, checkpoints=np.array(key), **inter)
        per_driver = entry["drivers"]
        res = {
            "kind": entry["kind"],
            "fit_seconds": entry["fit_seconds"],
            "intra": {d: per_driver[d]["validation"] for d in drivers if d in per_driver},
            "calibration": {d: per_driver[d]["calibration"] for d in drivers if d in per_driver},
            "intra_mean": {},
            "checkpoints": entry["checkpoints"],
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
        if entry["kind"] == "ddpg":
            res["selection"] = selection_rules(entry["checkpoints"])
        results[model] = res
    return results


def selection_rules(checkpoints: dict[str, str]) -> dict[str, dict]:
    """For each DDPG model-selection rule, the mean over drivers of the validation error of the
    episode it picks (read from the training history in each policy checkpoint)."""
    from .models import load_checkpoint
    from .report.uncertainty import mean_ci

    per_rule: dict[str, list[dict]] = {}
    kept_rule = None
    for driver, path in checkpoints.items():
        payload = load_checkpoint(path)
        history, sel = payload["history"], payload["selection"]
        kept_rule = sel["rule"]
        for rule, ep in sel["choices"].items():
            if ep and "validation" in history[ep - 1]:
                per_rule.setdefault(rule, []).append({"driver": driver, "episode": ep, **history[ep - 1]["validation"]})
    out = {}
    for rule, rows in per_rule.items():
        out[rule] = {k: float(np.mean([r[k] for r in rows])) for k in ("spacing_rmspe", "speed_rmspe", "episode")}
        out[rule]["kept"] = rule == kept_rule
        out[rule]["per_driver"] = {r["driver"]: {k: r[k] for k in ("spacing_rmspe", "speed_rmspe", "episode")} for r in rows}
        out[rule]["ci"] = {k: mean_ci([r[k] for r in rows]) for k in ("spacing_rmspe", "speed_rmspe")}
    return out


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


def _run(cfg: DictConfig, out: Path) -> dict:
    from .report import write_report

    prepare_process(cfg.threads)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    runs = out / "runs"
    stages = Stages(out / "stages" / "timings.json")
    t_start = time.perf_counter()

    ds = stages.run("data", dataset_from_config, cfg.data)
    # every job reads exactly the same resolved data
    cfg = OmegaConf.merge(cfg, {"data": {"path": str(Path(cfg.data.path).resolve())}})
    described = stages.run("describe", describe_stage, ds, out)
    styles = described["styles"]
    fitted = stages.run("calibrate", calibrate_stage, cfg, ds, runs)
    models = stages.run("validate", validate_stage, ds, fitted, out, styles)
    first_seed = int(cfg.seeds[0]) if "seeds" in cfg else int(cfg.seed)  # the bootstrap's and the oracle's noise seed
    floors = stages.run("floors", floors_stage, ds, first_seed)
    comparison = stages.run("compare", comparison_stage, ds, models, floors, first_seed, styles)
    adapt = None
    if cfg.adaptivity.model in fitted and len(ds.drivers) >= 3 and cfg.adaptivity.n_drivers > 0:
        adapt = stages.run("adapt", adaptivity.run_adaptivity, ds, fitted[cfg.adaptivity.model],
                           cfg.adaptivity, cfg.seed, out / "stages" / "adaptivity", runs / "tensorboard-adaptivity",
                           threads=cfg.threads, progress=cfg.progress)
    results = {
        "profile": cfg.name, "description": cfg.description, "data": {
            "name": cfg.data.name, "source": ds.source, "n_drivers": described["n_drivers"],
            "n_periods": described["n_periods"], "minutes": described["minutes"]},
        "table1": described["table1"], "styles": styles, "ari": described.get("ari"),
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
    run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
