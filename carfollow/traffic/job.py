"""The traffic job: string stability, ring waves, a traffic mix and platoon replay for the
checkpoints of a finished reproduce run (or any checkpoints), written as TRAFFIC.md.

Stages (each a batched closed-loop rollout per model, with progress bars):

1. string stability of every driver's model at each equilibrium speed (:mod:`.stability`);
2. the Sugiyama ring: one ring per driver's model, 22 vehicles of that model (:mod:`.ring`);
3. the traffic mix: rings of the ``mix.model`` drivers, per aggressive share and density (:mod:`.mix`);
4. platoon replay against observation (:mod:`.replay`), on synthetic platoons of the same drivers,
   and on the real platoons of the NGSIM I-80 pairs that chain (:mod:`.ngsim_chains`), when present;
5. ``traffic.json``, ``TRAFFIC.md`` and ``figures/traffic_*.png`` in the report folder.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from ..data.dataset import DT
from ..ledger import write_atomic
from ..models import load_checkpoint, load_policy
from ..runtime import prepare_process
from ..sim.chain import Drivers, ring_start, simulate_ring
from .mix import fundamental_figure, mix_experiment, summarize_mix
from .ngsim_chains import find_chains, replay_chains
from .replay import replay_platoons
from .ring import ring_measures, time_space_figure
from .stability import string_stability_many

log = logging.getLogger("carfollow.traffic")


def collect_models(cfg: DictConfig, report: Path) -> tuple[dict[str, dict], dict | None]:
    """``{model: {"kind": str, "checkpoints": {driver: path}}}`` from the report's results.json and
    ``cfg.checkpoints``; and the results (None without a results.json)."""
    models: dict[str, dict] = {}
    results = None
    path = report / "results.json"
    if path.exists():
        results = json.loads(path.read_text())
        for name, entry in (results.get("models") or {}).items():
            models[name] = {"kind": entry["kind"], "checkpoints": dict(entry["checkpoints"])}
    for item in cfg.checkpoints:
        name, _, file = str(item).rpartition("=")
        file = Path(file)
        payload = load_checkpoint(file)
        if not name:
            name = payload["kind"]
            try:
                name = OmegaConf.create(payload.get("config_yaml") or "{}").model.name or name
            except Exception:  # noqa: BLE001 - a checkpoint without a readable config keeps its kind
                pass
        models.setdefault(name, {"kind": payload["kind"], "checkpoints": {}})["checkpoints"][file.stem] = str(file)
    if cfg.models:
        unknown = sorted(set(cfg.models) - set(models))
        if unknown:
            raise KeyError(f"models {unknown} not found; have {sorted(models)}")
        models = {m: models[m] for m in cfg.models}
    if not models:
        raise FileNotFoundError(f"{path}: no results.json with checkpoints there, and no checkpoints=[...] given")
    if cfg.max_drivers > 0:
        for m in models.values():
            m["checkpoints"] = dict(sorted(m["checkpoints"].items())[:cfg.max_drivers])
    return models, results


def _styles(cfg: DictConfig, results: dict | None) -> dict[str, str] | None:
    if results and results.get("styles"):
        return dict(results["styles"])
    try:
        from .. import stats
        from ..pipeline.source import dataset_from_config

        return stats.kmeans_styles(dataset_from_config(cfg.data))
    except (FileNotFoundError, ValueError) as e:
        log.warning("no driving styles (no results.json styles, and the data gave none: %s): no traffic mix", e)
        return None


def run(cfg: DictConfig, out: str | Path) -> dict:
    prepare_process(cfg.threads)
    out = Path(out).resolve()
    report = Path(cfg.report).resolve()
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    models, results = collect_models(cfg, report)
    if results is not None:  # the calibrated drivers' data, as the reproduce run resolved it
        cfg = OmegaConf.merge(cfg, {"data": results["config"]["data"]})
    policies = {m: {d: load_policy(p) for d, p in sorted(e["checkpoints"].items())} for m, e in models.items()}
    timings, t_all = {}, time.perf_counter()
    res: dict = {"profile": (results or {}).get("profile", ""), "models": {m: {"kind": e["kind"]} for m, e in models.items()},
                 "config": OmegaConf.to_container(cfg, resolve=True)}

    t0 = time.perf_counter()
    for m, pols in policies.items():
        names = list(pols)
        per = string_stability_many([pols[d] for d in names], cfg.string_stability, progress=cfg.progress,
                                    desc=f"string stability {m}")
        res["models"][m]["string_stability"] = dict(zip(names, per))
    timings["string_stability"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    rc = cfg.ring
    steps = int(round(rc.duration / DT)) + 1
    for m, pols in policies.items():
        names = list(pols)
        drivers = Drivers([pols[d] for d in names], torch.arange(len(names)).unsqueeze(1).expand(-1, rc.vehicles).clone())
        speed0, spacing0 = ring_start(drivers, rc.length, rc.vehicle_length, kick=rc.kick)
        roll = simulate_ring(drivers, rc.length, speed0, spacing0, steps, rc.vehicle_length,
                             progress=cfg.progress, desc=f"ring {m}")
        rows = ring_measures(roll, rc.transient, rc.threshold)
        res["models"][m]["ring"] = {d: r for d, r in zip(names, rows)}
        # the ring that oscillates most: waves, where any driver's model makes them
        amps = [r["amplitude"] if r["amplitude"] == r["amplitude"] else -1.0 for r in rows]
        k = max(range(len(rows)), key=amps.__getitem__)
        time_space_figure(roll, k, figures / f"traffic_ring_{m}.png",
                          title=f"{m}, driver {names[k]} (largest amplitude): {rc.vehicles} vehicles on {rc.length:g} m")
    timings["ring"] = time.perf_counter() - t0

    styles = _styles(cfg, results)
    mc = cfg.mix
    if styles and mc.model in policies:
        t0 = time.perf_counter()
        rows = mix_experiment(policies[mc.model], styles, mc.shares, mc.densities, rc.vehicles, mc.draws, rc.duration,
                              rc.transient, rc.vehicle_length, rc.kick, rc.threshold, cfg.seed, progress=cfg.progress)
        res["mix"] = {"model": mc.model, "rings": rows, "summary": summarize_mix(rows),
                      "styles": {d: styles[d] for d in policies[mc.model] if d in styles}}
        fundamental_figure(res["mix"]["summary"], figures / "traffic_fundamental.png",
                           title=f"{mc.model} drivers on rings of {rc.vehicles}")
        timings["mix"] = time.perf_counter() - t0
    else:
        log.warning("traffic mix skipped: %s", "no styles" if not styles else f"no model {mc.model!r}")

    if cfg.platoon.enabled:
        t0 = time.perf_counter()
        res["platoon"] = platoon_stage(cfg, policies)
        timings["platoon"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        res["real_platoons"] = real_platoon_stage(cfg, policies)
        timings["real_platoons"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_all
    res["timings"] = timings
    write_atomic(out / "traffic.json", json.dumps(res, indent=2, default=_json_default))
    from ..report.traffic import write_traffic_report

    path = write_traffic_report(res, out)
    log.info("traffic report: %s (%.0f s)", path, timings["total"])
    return res


def platoon_stage(cfg: DictConfig, policies: dict[str, dict]) -> dict:
    from ..data.adapters import load_dataset

    pc = cfg.platoon
    path = Path(pc.path)
    if not path.exists():
        if not pc.generate:
            raise FileNotFoundError(f"{path}: no platoon dataset (platoon.generate=true makes synthetic ones)")
        from data_synth import GeneratorConfig
        from data_synth.platoon import PlatoonConfig, write_platoons

        s = cfg.data.synth
        log.info("generating synthetic platoons of the %d drivers (seed %d) into %s", s.drivers, s.seed, path)
        write_platoons(GeneratorConfig(drivers=s.drivers, seed=s.seed),
                       PlatoonConfig(runs=pc.runs, calibration=round(0.7 * pc.runs), seconds=pc.seconds), path)
    ds = load_dataset(path)
    platoons = [p for p in ds.platoons().values() if pc.split == "all" or p[0].split == pc.split]
    out = {"path": str(path), "split": pc.split, "models": {}}
    for m, pols in policies.items():
        usable = [p for p in platoons if all(q.driver in pols for q in p)]
        if not usable:
            log.warning("platoon replay of %s skipped: no platoon whose drivers all have a model", m)
            continue
        out["models"][m] = replay_platoons(pols, usable, progress=cfg.progress)
    return out


def real_platoon_stage(cfg: DictConfig, policies: dict[str, dict]) -> dict:
    """The NGSIM I-80 chains (:mod:`.ngsim_chains`) replayed closed loop by every model; a
    ``skipped`` reason instead when the data is absent or holds no chain."""
    pc = cfg.platoon
    if not str(pc.real or "").strip():
        return {"skipped": "platoon.real is empty"}
    path = Path(pc.real)
    if not (path / "manifest.csv").exists():
        log.info("real platoons skipped: no NGSIM I-80 data at %s", path)
        return {"path": str(path), "skipped": f"no NGSIM I-80 data at {path}"}
    chains = find_chains(path, pc.real_min_seconds)
    if not chains:
        return {"path": str(path), "skipped": "no pairs chain"}
    out = {"path": str(path), "chains": len(chains), "followers": [len(c) for c in chains],
           "seconds": [round(len(c[0]) * DT, 1) for c in chains], "periods": [[p.period for p in c] for c in chains],
           "models": {}}
    for m, pols in policies.items():
        out["models"][m] = replay_chains(pols, chains)
    return out


def _json_default(x):
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")
