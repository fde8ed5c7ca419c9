"""Platoons: every driver of the pool behind one leader, in a chain, for closed-loop replay.

Each platoon run draws an order of the drivers (seeded), puts them one behind the other behind a
leader and simulates them together: driver k perceives (with its delay, thresholds and errors,
:class:`~data_synth.driver.DriverBank`) the car ahead, which is driver k - 1 (the leader for
k = 1). The run is the package's own closed loop (``carfollow.sim.chain.simulate_platoon``, the
one stepping core, float64) with the drivers' law as its policy (:class:`~data_synth.policy.DriverLawPolicy`),
so every car moves by Eq. 3 and each follower's recorded spacing is exactly the trapezoid of
its relative speed. Each driver gets one period per run, with the run's ``platoon`` id and its
``platoon_position``; the driver ids and parameters are those ``data_synth.generate`` draws for
the same seed, driver count, aggressive fraction and spread (the drivers are drawn first, from
the same generator), so models calibrated on that dataset can drive these platoons.

The human driver model was built for one car behind a leader; in a chain its delays sometimes
add up to a collision at the tail. Such a run is drawn again (new order and leader, at most
``MAX_ATTEMPTS`` times, logged), so the platoons kept are collision-free: a selection, said here.

The leader: a target speed that jumps every 8-30 s to a value uniform in [0.3, 1.3] x the run's
base speed (a stop with probability 0.15); the leader's aim moves towards it at -0.8/+0.6 m/s^2
(as the radar leaders' of ``data_synth.radar``) and the leader follows its aim with a
first-order lag of 3 s, its acceleration clipped to [-3, 2] m/s^2; the base speed of a run is
uniform in [6, 18] m/s.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from carfollow.data.dataset import DT, Dataset, Period
from carfollow.sim.chain import Drivers, simulate_platoon

from .generate import GeneratorConfig, draw_drivers
from .policy import DriverLawPolicy

log = logging.getLogger("data_synth")
#: Draws of a run (order and leader) before giving up when the synthetic drivers collide.
MAX_ATTEMPTS = 20


@dataclass
class PlatoonConfig:
    runs: int = 10
    """Platoon runs; each gives every driver one period."""
    calibration: int = 7
    """Of those, runs in the calibration split (the rest validate)."""
    seconds: float = 120.0
    """Recorded length of a run, s (after a 30 s warm-up behind a steady leader)."""


def leader_speed(rng: np.random.Generator, steps: int, warmup: int, dt: float = DT) -> np.ndarray:
    base = rng.uniform(6.0, 18.0)
    v = np.empty(steps)
    v[0] = base
    target, aim, next_change = base, base, warmup
    for t in range(1, steps):
        if t >= next_change:
            target = 0.0 if rng.random() < 0.15 else rng.uniform(0.3 * base, 1.3 * base)
            next_change = t + int(rng.uniform(8.0, 30.0) / dt)
        aim += float(np.clip(target - aim, -0.8 * dt, 0.6 * dt))
        a = np.clip((aim - v[t - 1]) / 3.0, -3.0, 2.0)
        v[t] = max(0.0, v[t - 1] + a * dt)
    return v


def _run(drivers, rng: np.random.Generator, warm: int, n: int):
    """One platoon run: (the drivers in their drawn order, recorded (n, 4, K) v_leader, v_follower,
    spacing, a_follower), simulated by the package's one stepping core (``simulate_platoon``) with
    the generator's law as the policy (one sample past the record, for the last realised
    acceleration; the leader's last speed is repeated for it)."""
    K = len(drivers)
    order = rng.permutation(K)
    chain = [drivers[i] for i in order]
    vl = leader_speed(rng, warm + n, warm)
    gap = np.array([d.s0 + 1.5 * d.theta * vl[0] for d in chain]) + 2.0
    law = DriverLawPolicy(chain, per_vehicle=True, rng=rng)
    leader = torch.as_tensor(np.append(vl, vl[-1])).unsqueeze(0)
    roll = simulate_platoon(Drivers.uniform(law, 1, K), leader, torch.full((1, K), float(vl[0]), dtype=torch.float64),
                            torch.as_tensor(gap).unsqueeze(0), dt=DT)
    speed, spacing = roll.speed[0], roll.spacing[0]  # (K, warm + n + 1)
    rec = np.empty((n, 4, K))
    rec[:, 0, 0] = vl[warm:]
    rec[:, 0, 1:] = speed[:-1, warm:warm + n].numpy().T
    rec[:, 1] = speed[:, warm:warm + n].numpy().T
    rec[:, 2] = spacing[:, warm:warm + n].numpy().T
    rec[:, 3] = (speed[:, warm + 1:] - speed[:, warm:warm + n]).numpy().T / DT  # the realised acceleration
    return chain, rec


def generate_platoons(gen: GeneratorConfig, cfg: PlatoonConfig) -> tuple[Dataset, pd.DataFrame]:
    """``(Dataset, drivers table)``: ``cfg.runs`` platoons of all ``gen.drivers`` drivers."""
    if not 0 <= cfg.calibration <= cfg.runs or cfg.runs < 1:
        raise ValueError(f"platoon runs={cfg.runs}, calibration={cfg.calibration}: need 0 <= calibration <= runs, runs >= 1")
    rng = np.random.default_rng(gen.seed)
    drivers = draw_drivers(gen, rng)
    warm = int(round(30.0 / DT))
    n = int(round(cfg.seconds / DT)) + 1
    splits = np.where(rng.permutation(cfg.runs) < cfg.calibration, "calibration", "validation")
    periods = []
    for run in range(cfg.runs):
        for attempt in range(MAX_ATTEMPTS):
            chain, rec = _run(drivers, rng, warm, n)
            if (rec[:, 2] > 0).all():
                break
            log.info("platoon run %d: a synthetic driver collided (attempt %d); drawing the run again", run, attempt + 1)
        else:
            raise RuntimeError(f"platoon run {run}: the synthetic drivers collided in {MAX_ATTEMPTS} draws; try another seed")
        pid = f"P{run + 1:03d}"
        for k, d in enumerate(chain):
            periods.append(Period(d.driver, f"{pid}-{d.driver}", str(splits[run]), rec[:, 0, k].copy(),
                                  rec[:, 1, k].copy(), rec[:, 2, k].copy(), rec[:, 3, k].copy(), t0=0.0,
                                  source=f"synthetic platoons seed {gen.seed}", platoon=pid, platoon_position=k + 1))
    ds = Dataset(periods, name=f"synthetic-platoons-seed{gen.seed}", source="data_synth",
                 meta={"generator": "data_synth.platoon", "seed": gen.seed})
    return ds, pd.DataFrame([d.as_dict() for d in drivers])


def write_platoons(gen: GeneratorConfig, cfg: PlatoonConfig, out, force: bool = False):
    """Generate and write ``out/dataset.parquet`` (with the platoon columns) and ``out/drivers.csv``."""
    import json
    from dataclasses import asdict
    from pathlib import Path

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise FileExistsError(f"{out}: folder is not empty; pass --force to overwrite")
        for name in ("dataset.parquet", "drivers.csv", "config.json"):
            (out / name).unlink(missing_ok=True)
    ds, table = generate_platoons(gen, cfg)
    out.mkdir(parents=True, exist_ok=True)
    ds.save(out / "dataset.parquet")
    table.to_csv(out / "drivers.csv", index=False, float_format="%.6g")
    (out / "config.json").write_text(json.dumps({"generator": asdict(gen), "platoons": asdict(cfg)}, indent=2) + "\n")
    return out
