"""Closed-loop throughput on rings of 22 vehicles, 10 minutes at dt = 0.1 s, on one core; and
SUMO's own IDM on the same rings, like for like.

    python experiments/bench_traffic.py                 # 1 ring and 100 rings, IDM and DDPGvRT, vs SUMO
    python experiments/bench_traffic.py --rings 20 --minutes 10 --repeats 3

Targets (issue 14, on the batch of R rings): >= 1 M vehicle-steps/s for the IDM and >= 200 k for
the DDPGvRT actor (history 10, 30 inputs, the RT variants' hidden width; untrained weights: the
speed of a forward pass does not depend on them). With the optional ``[sumo]`` extra, SUMO's IDM
(``carfollow.sumo.sumo_ring_idm``, libsumo) runs one ring, then R rings in one simulation, and the
ratios compare one ring with one ring and R rings with R rings. SUMO's time is its own
``simulationStep`` time; the libsumo reads of every vehicle's speed and odometer (2 per vehicle and
step, needed for its trajectories) are timed apart and printed, not counted. Every rate is given per
wall-second and per CPU-second of this process (libsumo runs in it; the CPU figure is what one core
delivers when other jobs share the machine).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from carfollow.models.ddpg.networks import DDPGPolicy
from carfollow.models.idm import PARAM_NAMES, IDMPolicy
from carfollow.models.nets import BatchedMLP, generators
from carfollow.runtime import prepare_process
from carfollow.sim.chain import Drivers, ring_start, simulate_ring

IDM_PARAMS = {"v0": 30.0, "T": 1.2, "a_max": 1.0, "b_comf": 1.5, "beta": 4.0, "s0": 2.0}
TARGETS = {"idm": 1_000_000, "ddpg_vrt": 200_000}


def time_ring(policy, rings: int, vehicles: int, length: float, steps: int, dtype, repeats: int):
    """(best wall seconds, best CPU seconds of this process, vehicle-steps) of one batched ring rollout."""
    drivers = Drivers.uniform(policy, rings, vehicles)
    speed0, spacing0 = ring_start(drivers, length, 5.0, kick=1.0, dtype=dtype)
    wall = cpu = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        simulate_ring(drivers, length, speed0, spacing0, steps)
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return wall, cpu, rings * vehicles * (steps - 1)


def time_sumo(rings: int, vehicles: int, length: float, minutes: float, repeats: int) -> dict:
    """SUMO's IDM on ``rings`` rings in one simulation: the best of ``repeats`` runs, per field."""
    from carfollow.sumo import sumo_ring_idm

    best: dict = {}
    for _ in range(repeats):
        out = sumo_ring_idm(vehicles, length, minutes * 60.0, 0.1, IDM_PARAMS, rings=rings)
        for k in ("step_seconds", "step_cpu_seconds", "read_seconds", "read_cpu_seconds", "seconds"):
            best[k] = min(best.get(k, float("inf")), out[k])
        best["vehicle_steps"] = out["vehicle_steps"]
    return best


def rate(n: float, seconds: float) -> str:
    return f"{n / seconds / 1e6:6.3f} M/s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rings", type=int, default=100, help="R: rings in the batch (and in SUMO's R-ring run)")
    ap.add_argument("--vehicles", type=int, default=22)
    ap.add_argument("--length", type=float, default=230.0)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    prepare_process(1)
    dtype = getattr(torch, args.dtype)
    steps = int(round(args.minutes * 600)) + 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} CPUs, load average "
          f"{load:.1f} at start; torch {torch.__version__}, 1 thread, {args.dtype}, best of {args.repeats}")
    print(f"ring: {args.vehicles} vehicles on {args.length:g} m, {args.minutes:g} min at dt = 0.1 s; 1 ring, and "
          f"{args.rings} rings batched")
    idm = IDMPolicy(torch.tensor([[IDM_PARAMS[k] for k in PARAM_NAMES]]))
    actor = BatchedMLP(1, 30, 100, 1, generators([0])).requires_grad_(False)
    policies = {"idm": idm, "ddpg_vrt": DDPGPolicy(actor, history=10, max_acc=3.0)}
    ours: dict = {}
    for rings in sorted({1, args.rings}):
        for name, policy in policies.items():
            wall, cpu, vsteps = time_ring(policy, rings, args.vehicles, args.length, steps, dtype, args.repeats)
            ours[name, rings] = (wall, cpu, vsteps)
            target = ""
            if rings == args.rings:
                verdict = lambda r, n=name: "meets" if r >= TARGETS[n] else "MISSES"  # noqa: E731
                target = (f"; target {TARGETS[name] / 1e6:g} M/s: wall {verdict(vsteps / wall)}, "
                          f"cpu {verdict(vsteps / cpu)}")
            print(f"  ours {name:9s} {rings:4d} ring(s) {vsteps:>11,d} vehicle-steps: wall {wall:7.2f} s = "
                  f"{rate(vsteps, wall)}, cpu {cpu:7.2f} s = {rate(vsteps, cpu)}{target}")
    try:
        import carfollow.sumo.session as session

        session.require_libsumo()
    except ImportError:
        print("SUMO not installed: `make setup-sumo` (then this prints the ratios to SUMO's own IDM on the same rings)")
        return
    for rings in sorted({1, args.rings}):
        s = time_sumo(rings, args.vehicles, args.length, args.minutes, args.repeats)
        n = s["vehicle_steps"]
        print(f"  SUMO IDM  {rings:4d} ring(s) {n:>11,d} vehicle-steps: simulationStep wall {s['step_seconds']:7.2f} s = "
              f"{rate(n, s['step_seconds'])}, cpu {s['step_cpu_seconds']:7.2f} s = {rate(n, s['step_cpu_seconds'])}; "
              f"reads (not counted) wall {s['read_seconds']:.2f} s, cpu {s['read_cpu_seconds']:.2f} s")
        for name in policies:
            wall, cpu, vsteps = ours[name, rings]
            print(f"  ratio {name:9s} / SUMO IDM, {rings} ring(s) vs {rings}: per wall-second "
                  f"{(vsteps / wall) / (n / s['step_seconds']):6.2f}x, per CPU-second "
                  f"{(vsteps / cpu) / (n / s['step_cpu_seconds']):6.2f}x")


if __name__ == "__main__":
    main()
