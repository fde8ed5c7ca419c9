"""Calibrate one model kind on one driver (or all drivers) and score it.

    python -m carfollow.train model=ddpg_vrt driver=3
    python -m carfollow.train model=idm driver=all
    python -m carfollow.train -m model=ddpg_s,ddpg_v driver=0,1,2 seed=0,1 hydra/launcher=local
    python -m carfollow.train model=ddpg_v driver=all seeds=[0,1,2]   # 3 seeds in one process

Each job writes, under its Hydra output folder: ``models/<driver>.pt`` (checkpoints that load
with ``torch.load(weights_only=True)``), ``tb/`` (TensorBoard), ``metrics.json`` (calibration
and validation RMSPE, MSE and collisions per driver) and ``config.yaml``. A job whose
``metrics.json`` exists is skipped unless ``force=true``; an interrupted one resumes from its
checkpoints. A job of several ``seeds`` (folder ``seeds-0-1-2``) writes each seed's ``models/``,
``tb/`` and ``metrics.json`` to ``seed-<s>/`` inside it, and a ``metrics.json`` of all of them.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from .config import register_configs, seed_folder
from .data.dataset import Dataset
from .data.source import dataset_from_config
from .ledger import FitClock, write_atomic
from .models import FitTask, get_kind, load_policy
from .runtime import prepare_process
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
    if driver.lstrip("-").isdigit() and -len(ds.drivers) <= int(driver) < len(ds.drivers):
        return [ds.drivers[int(driver)]]
    raise KeyError(f"{ds.source}: no driver {driver!r}; drivers are {ds.drivers[:8]}"
                   f"{' ...' if len(ds.drivers) > 8 else ''} (or an index 0..{len(ds.drivers) - 1}, or 'all')")


def score_checkpoints(ds: Dataset, checkpoints: dict[str, Path]) -> dict[str, dict]:
    scores = {}
    for driver, path in checkpoints.items():
        policy = load_policy(path)
        own = ds.select(driver)
        scores[driver] = {split: score_policy(policy, own.select(split=split))
                          for split in ("calibration", "validation")}
    return scores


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
    out_dir = Path(out_dir)
    metrics_path = out_dir / "metrics.json"
    if metrics_path.exists() and not cfg.force:
        log.info("%s exists: job finished before, skipping (force=true to redo)", metrics_path)
        return json.loads(metrics_path.read_text())
    out_dir.mkdir(parents=True, exist_ok=True)
    config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    (out_dir / "config.yaml").write_text(config_yaml)

    ds = dataset_from_config(cfg.data)
    drivers = resolve_drivers(ds, cfg.driver)
    seeds = job_seeds(cfg)
    folders = seed_dirs(out_dir, seeds)
    model_node = cfg.model
    tweaks = OmegaConf.create(cfg.tweaks or "{}")
    if cfg.model.kind in tweaks:  # merging into the typed node rejects unknown keys
        model_node = OmegaConf.merge(cfg.model, tweaks[cfg.model.kind])
    model_cfg = OmegaConf.to_object(model_node)
    kind = get_kind(model_cfg.kind)
    log.info("fitting %s (%s) on %d driver(s) of %s: %d periods, %.0f min%s",
             model_cfg.name, model_cfg.kind, len(drivers), ds.source, len(ds.select(drivers)),
             ds.select(drivers).minutes, f", seeds {seeds}" if len(seeds) > 1 else "")
    tasks = [FitTask(model=model_cfg, data=ds.select(drivers), drivers=drivers, seed=s, out_dir=folders[s],
                     log_dir=folders[s] / "tb", config_yaml=config_yaml, force=cfg.force, progress=cfg.progress,
                     selection_holdout=float(cfg.selection_holdout)) for s in seeds]
    clock_path = out_dir / "fit_time.json"
    if cfg.force:
        clock_path.unlink(missing_ok=True)
    with FitClock(clock_path) as clock:
        fitted = kind.fit_tasks(tasks, out_dir)
    fit_s = clock.this
    results = {}
    for s, checkpoints in zip(seeds, fitted):
        scores = score_checkpoints(ds, checkpoints)
        results[s] = {
            "model": model_cfg.name, "kind": model_cfg.kind, "data": cfg.data.name, "source": ds.source,
            "seed": s, "selection_holdout": float(cfg.selection_holdout),
            # a job of several seeds: each seed's share of the job's time
            "fit_seconds": fit_s / len(seeds),
            # with the invocations an interruption cut short (including work they lost)
            "fit_seconds_all": (clock.before + fit_s) / len(seeds), "invocations": clock.invocations,
            "checkpoints": {d: str(p) for d, p in checkpoints.items()},
            "drivers": scores,
        }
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
                  "per_seed": {str(s): r for s, r in results.items()}}
    write_atomic(metrics_path, json.dumps(result, indent=2))  # written last: its presence means the job finished
    return result


def per_seed_results(metrics: dict) -> dict[int, dict]:
    """A job's ``metrics.json`` as ``{seed: one-seed result}``, for one seed or several."""
    if "per_seed" in metrics:
        return {int(s): r for s, r in metrics["per_seed"].items()}
    return {int(metrics["seed"]): metrics}


register_configs()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
def main(cfg: DictConfig) -> None:
    run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
