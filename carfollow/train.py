"""Calibrate one model kind on one driver (or all drivers) and score it.

    python -m carfollow.train model=ddpg_vrt driver=3
    python -m carfollow.train model=idm driver=all
    python -m carfollow.train -m model=ddpg_s,ddpg_v driver=0,1,2 seed=0,1 hydra/launcher=local

Each job writes, under its Hydra output folder: ``models/<driver>.pt`` (checkpoints that load
with ``torch.load(weights_only=True)``), ``tb/`` (TensorBoard), ``metrics.json`` (calibration
and validation RMSPE, MSE and collisions per driver) and ``config.yaml``. A job whose
``metrics.json`` exists is skipped unless ``force=true``; an interrupted one resumes from its
checkpoints.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from .config import register_configs
from .data.dataset import Dataset
from .data.source import dataset_from_config
from .ledger import FitClock, write_atomic
from .models import FitTask, get_kind, load_checkpoint, load_policy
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


def checkpoint_diagnostics(checkpoints: dict[str, Path]) -> dict[str, dict]:
    """What each fitter flagged about its fit (e.g. IDM parameters pinned at a bound), per driver."""
    out = {}
    for driver, path in checkpoints.items():
        diag = load_checkpoint(path).get("diagnostics")
        if diag:
            out[driver] = diag
    return out


def run(cfg: DictConfig, out_dir: Path) -> dict:
    """The job, callable without Hydra's launcher (tests compose a config and call this)."""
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
    model_node = cfg.model
    tweaks = OmegaConf.create(cfg.tweaks or "{}")
    if cfg.model.kind in tweaks:  # merging into the typed node rejects unknown keys
        model_node = OmegaConf.merge(cfg.model, tweaks[cfg.model.kind])
    model_cfg = OmegaConf.to_object(model_node)
    kind = get_kind(model_cfg.kind)
    cal, val = (ds.select(drivers, split=s) for s in ("calibration", "validation"))
    log.info("fitting %s (%s) on %d driver(s) of %s: %d calibration periods (%.0f min) to fit on; "
             "%d validation periods (%.0f min) held out for scoring", model_cfg.name, model_cfg.kind,
             len(drivers), ds.source, len(cal), cal.minutes, len(val), val.minutes)
    task = FitTask(model=model_cfg, data=ds.select(drivers), drivers=drivers, seed=cfg.seed, out_dir=out_dir,
                   log_dir=out_dir / "tb", config_yaml=config_yaml, force=cfg.force, progress=cfg.progress)
    clock_path = out_dir / "fit_time.json"
    if cfg.force:
        clock_path.unlink(missing_ok=True)
    with FitClock(clock_path) as clock:
        checkpoints = kind.fit(task)
    fit_s = clock.this
    scores = score_checkpoints(ds, checkpoints)
    result = {
        "model": model_cfg.name, "kind": model_cfg.kind, "data": cfg.data.name, "source": ds.source,
        "seed": cfg.seed, "fit_seconds": fit_s,
        # with the invocations an interruption cut short (including work they lost)
        "fit_seconds_all": clock.before + fit_s, "invocations": clock.invocations,
        # both times are the whole job's, all its drivers together (batched kinds fit them at once)
        "fit_seconds_scope": "job", "fit_drivers": len(drivers),
        "checkpoints": {d: str(p) for d, p in checkpoints.items()},
        "drivers": scores,
    }
    diagnostics = checkpoint_diagnostics(checkpoints)
    if diagnostics:
        result["diagnostics"] = diagnostics
    for d, s in scores.items():
        v = s["validation"]
        if v:
            log.info("%s %s: validation spacing RMSPE %.3f, speed RMSPE %.3f, collisions %d/%d",
                     model_cfg.name, d, v["spacing_rmspe"], v["speed_rmspe"], v["collisions"], v["periods"])
    write_atomic(metrics_path, json.dumps(result, indent=2))  # written last: its presence means the job finished
    return result


register_configs()


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
def main(cfg: DictConfig) -> None:
    run(cfg, Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
