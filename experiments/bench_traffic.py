"""Closed-loop throughput: 100 rings of 22 vehicles, 10 minutes at dt = 0.1 s, on one core.

    python experiments/bench_traffic.py                 # IDM and a DDPGvRT-shaped actor
    python experiments/bench_traffic.py --rings 100 --minutes 10 --repeats 3

Targets (issue 14): >= 1 M vehicle-steps/s for the IDM and >= 200 k for the DDPGvRT actor
(history 10, 30 inputs, the RT variants' hidden width; untrained weights: the speed of a
forward pass does not depend on them). Side by side with SUMO's own IDM on the same ring
through libsumo (``carfollow.sumo.sumo_ring_idm``, the optional ``[sumo]`` extra): the ratio of
vehicle-steps per second is printed when it is installed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rings", type=int, default=100)
    ap.add_argument("--vehicles", type=int, default=22)
    ap.add_argument("--length", type=float, default=230.0)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    prepare_process(1)
    dtype = getattr(torch, args.dtype)
    steps = int(round(args.minutes * 600)) + 1
    print(f"ring: {args.vehicles} vehicles on {args.length:g} m, {args.minutes:g} min at dt = 0.1 s, {args.rings} rings "
          f"batched, {args.dtype}, 1 thread (best of {args.repeats})")
    idm = IDMPolicy(torch.tensor([[IDM_PARAMS[k] for k in PARAM_NAMES]]))
    actor = BatchedMLP(1, 30, 100, 1, generators([0])).requires_grad_(False)
    policies = {"idm": idm, "ddpg_vrt": DDPGPolicy(actor, history=10, max_acc=3.0)}
    print("  (wall: elapsed time; cpu: this single-threaded process's CPU time, what one core delivers when other "
          "jobs share the machine)")
    rates = {}
    for name, policy in policies.items():
        wall, cpu, vsteps = time_ring(policy, args.rings, args.vehicles, args.length, steps, dtype, args.repeats)
        rates[name] = vsteps / wall
        verdict = lambda r, n=name: "meets" if r >= TARGETS[n] else "MISSES"  # noqa: E731
        print(f"  {name:9s} {vsteps:>11,d} vehicle-steps: wall {wall:6.2f} s = {vsteps / wall / 1e6:6.2f} M/s "
              f"({verdict(vsteps / wall)}), cpu {cpu:6.2f} s = {vsteps / cpu / 1e6:6.2f} M/s ({verdict(vsteps / cpu)}); "
              f"target {TARGETS[name] / 1e6:g} M/s")
    try:
        from carfollow.sumo import sumo_ring_idm
    except ImportError:
        print("SUMO not installed: `make setup-sumo` (then this prints the ratio to SUMO's own IDM on the same ring)")
        return
    sumo = sumo_ring_idm(args.vehicles, args.length, args.minutes * 60.0, 0.1, IDM_PARAMS)
    sumo_rate = sumo["vehicle_steps"] / sumo["seconds"]
    print(f"  sumo IDM  {sumo['vehicle_steps']:>11,d} vehicle-steps in {sumo['seconds']:6.2f} s = {sumo_rate / 1e6:6.2f} M/s "
          f"(one ring, libsumo)")
    for name, rate in rates.items():
        print(f"  ratio {name} / SUMO IDM: {rate / sumo_rate:.1f}x")


if __name__ == "__main__":
    main()
