"""Orchestration: drivers -> radar logs -> car-following filter -> 100 periods per driver.

Everything random comes from one ``numpy.random.default_rng(seed)`` handed down, in a fixed
order, so a seed gives the same dataset on every machine with the same numpy.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from carfollow.data.dataset import DT, Dataset, Period
from carfollow.data.radar_filter import FilterOptions, extract_periods

from .driver import DriverParams, draw_driver
from .radar import TrafficParams, simulate_logs

log = logging.getLogger("data_synth")


@dataclass
class GeneratorConfig:
    drivers: int = 20
    periods: int = 100             # per driver
    calibration: int = 70          # of those, per driver; the rest are validation
    aggressive_fraction: float = 0.5
    seed: int = 0
    trip_seconds: float = 1500.0   # length of one simulated trip (after a 60 s warm-up)
    spread: float = 1.0            # scales the within-style sd of driver parameters
    max_rounds: int = 20           # simulation rounds before giving up on a driver's quota
    traffic: TrafficParams = field(default_factory=TrafficParams)
    filter: FilterOptions = field(default_factory=FilterOptions)


def draw_drivers(cfg: GeneratorConfig, rng: np.random.Generator) -> list[DriverParams]:
    n_aggr = round(cfg.aggressive_fraction * cfg.drivers)
    styles = np.array(["aggressive"] * n_aggr + ["conservative"] * (cfg.drivers - n_aggr))
    styles = styles[rng.permutation(cfg.drivers)]
    width = max(2, len(str(cfg.drivers)))
    return [draw_driver(rng, f"D{i + 1:0{width}d}", str(s), cfg.spread) for i, s in enumerate(styles)]


def generate(cfg: GeneratorConfig, progress: bool = True) -> tuple[Dataset, pd.DataFrame]:
    """The synthetic dataset and the table of drivers (true style and every parameter)."""
    if not 0 <= cfg.calibration <= cfg.periods:
        raise ValueError(f"calibration={cfg.calibration} must be within [0, periods={cfg.periods}]")
    if cfg.drivers < 1 or cfg.periods < 1:
        raise ValueError("need at least one driver and one period")
    if not 0.0 <= cfg.aggressive_fraction <= 1.0:
        raise ValueError(f"aggressive_fraction={cfg.aggressive_fraction} must be within [0, 1]")
    if cfg.trip_seconds < 4 * cfg.filter.min_duration:
        raise ValueError(f"trip_seconds={cfg.trip_seconds} is too short for {cfg.filter.min_duration} s periods")
    rng = np.random.default_rng(cfg.seed)
    drivers = draw_drivers(cfg, rng)
    pools: dict[str, list[Period]] = {d.driver: [] for d in drivers}
    # about one period of > 15 s per 45 s of driving; aim a little high to need one round
    per_trip = max(1.0, cfg.trip_seconds / 45.0)
    t0 = time.perf_counter()
    trip_no = {d.driver: 0 for d in drivers}
    for rnd in range(cfg.max_rounds):
        lanes = []
        for d in drivers:
            need = cfg.periods - len(pools[d.driver])
            if need > 0:
                lanes += [d] * max(1, math.ceil(1.15 * need / per_trip))
        if not lanes:
            break
        hours = len(lanes) * cfg.trip_seconds / 3600
        bar = _progress(progress, total=round(hours, 2), desc=f"round {rnd + 1}: {len(lanes)} trips, h driven")
        logs = simulate_logs(lanes, cfg.trip_seconds, rng, cfg.traffic,
                             on_block=lambda frac, bar=bar, hours=hours: bar.update_to(round(frac * hours, 2)))
        bar.close()
        for d, frame in zip(lanes, logs):
            trip = trip_no[d.driver]
            trip_no[d.driver] += 1
            found = extract_periods(frame, d.driver, cfg.filter, prefix=f"{d.driver}-t{trip:02d}-",
                                    source=f"synthetic seed {cfg.seed}, driver {d.driver}, trip {trip}")
            pools[d.driver] += found
        have = sum(min(len(p), cfg.periods) for p in pools.values())
        log.info("round %d: %d trips simulated, %d of %d periods found (%.1f s)", rnd + 1, len(lanes), have,
                 cfg.drivers * cfg.periods, time.perf_counter() - t0)
    periods: list[Period] = []
    for d in drivers:
        pool = pools[d.driver]
        if len(pool) < cfg.periods:
            raise RuntimeError(f"driver {d.driver}: only {len(pool)} periods after {cfg.max_rounds} rounds")
        pick = np.sort(rng.choice(len(pool), cfg.periods, replace=False))
        order = rng.permutation(cfg.periods)
        split = np.where(order < cfg.calibration, "calibration", "validation")
        for j, (i, s) in enumerate(zip(pick, split)):
            p = pool[i]
            p.period = f"{d.driver}-{j:03d}"
            p.split = str(s)
            periods.append(p)
    ds = Dataset(periods, name=f"synthetic-seed{cfg.seed}", source="data_synth", dt=DT,
                 meta={"generator": "data_synth", "seed": cfg.seed})
    table = pd.DataFrame([d.as_dict() for d in drivers])
    log.info("generated %d drivers x %d periods (%.0f min) in %.1f s", cfg.drivers, cfg.periods,
             ds.minutes, time.perf_counter() - t0)
    return ds, table


def write(cfg: GeneratorConfig, out: str | Path, force: bool = False, progress: bool = True) -> Path:
    """Generate and write ``out/dataset.parquet``, ``out/drivers.csv`` and ``out/config.json``.

    Everything is generated into a temporary folder beside ``out`` first; only a complete dataset
    is moved into place (the whole folder renamed when ``out`` is new or empty, else, with
    ``force``, each file replaced). An invalid setting, an error or a kill during generation
    leaves an existing dataset as it was.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise FileExistsError(f"{out}: folder is not empty; pass --force to overwrite")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        ds, table = generate(cfg, progress=progress)
        tmp.mkdir()
        ds.save(tmp / "dataset.parquet")
        table.to_csv(tmp / "drivers.csv", index=False, float_format="%.6g")
        (tmp / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        if not out.exists():
            os.rename(tmp, out)
        else:  # other files of the user's folder stay; ours are replaced one by one, atomically
            for name in ("dataset.parquet", "drivers.csv", "config.json"):
                os.replace(tmp / name, out / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


class _NoBar:
    def update_to(self, n):
        pass

    def close(self):
        pass


class _Bar:
    def __init__(self, total, desc):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="h", leave=False)

    def update_to(self, n):
        self.bar.update(n - self.bar.n)

    def close(self):
        self.bar.close()


def _progress(enabled: bool, total: float, desc: str):
    if not enabled:
        return _NoBar()
    try:
        return _Bar(total, desc)
    except ImportError:  # pragma: no cover
        return _NoBar()
