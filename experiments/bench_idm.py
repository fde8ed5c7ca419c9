"""Time of one driver's full IDM calibration (paper settings: 12 GA runs, population 300, at most
300 generations, 100 stall generations) against the 60 s target and against slower baselines.

    python experiments/bench_idm.py                      # synthetic driver 0 if available, else NGSIM
    python experiments/bench_idm.py --data ngsim --workers 1,2

Data: the first driver of the synthetic dataset (``runs/data/synthetic-d20-p100-s0``, generated
there by ``python -m data_synth`` when missing, as ``make data`` does): 70 calibration periods of
~25 s like a paper driver; or (``--data ngsim``) 70 NGSIM I-80 training pairs cut to 25 s.

Baselines, timed on the same random populations of 300 and extrapolated to the generations the
full calibration actually ran:
  * loop:      one simulator call per parameter set (M = 1), as a non-batched GA fitness would do;
  * unbatched-storage: the population batched (M = 300) but simulated by the simulator's
    list-and-stack path (its autograd path, what every rollout used before the preallocated path).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from carfollow.data import PeriodBatch, load_dataset
from carfollow.models.calibrate_ga import SpacingObjective, calibrate
from carfollow.models.idm import IDMConfig, IDMPolicy
from carfollow.runtime import prepare_process
from carfollow.sim import simulator
from carfollow.sim.metrics import pooled_rmspe

TARGET_S = 60.0
NGSIM = ROOT.parent / "shared" / "data" / "ngsim_i80"


def benchmark_driver(choice: str, synthetic: Path):
    """(label, calibration periods) of one driver."""
    if choice in ("auto", "synthetic"):
        if not synthetic.exists() and (ROOT / "data_synth" / "__main__.py").exists():
            print(f"generating the synthetic drivers into {synthetic} (python -m data_synth) ...", flush=True)
            subprocess.run([sys.executable, "-m", "data_synth", "--out", str(synthetic), "--seed", "0", "--quiet"],
                           check=True, cwd=ROOT)
        if synthetic.exists():
            ds = load_dataset(synthetic)
            driver = ds.drivers[0]
            return f"synthetic driver {driver} of {synthetic}", ds.select(driver, split="calibration").periods
        if choice == "synthetic":
            raise SystemExit("no synthetic data and no data_synth to generate it; use --data ngsim")
    ds = load_dataset(NGSIM).select(split="calibration")
    n = 250
    periods = [replace(p, v_leader=p.v_leader[:n], v_follower=p.v_follower[:n], spacing=p.spacing[:n],
                       a_follower=None if p.a_follower is None else p.a_follower[:n]) for p in ds.periods[:70]]
    return "70 NGSIM I-80 training pairs, first 25 s each", periods


def per_generation_seconds(fn, populations) -> float:
    fn(populations[0])  # warm-up
    t = time.perf_counter()
    for X in populations:
        fn(X)
    return (time.perf_counter() - t) / len(populations)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", choices=("auto", "synthetic", "ngsim"), default="auto")
    ap.add_argument("--synthetic-path", type=Path, default=ROOT / "runs" / "data" / "synthetic-d20-p100-s0",
                    help="synthetic dataset (generated there by data_synth when missing; `make data` location)")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts to time (default 1,2)")
    ap.add_argument("--lockstep", type=int, default=IDMConfig.lockstep)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-generations", type=int, default=2,
                    help="random populations of 300 each baseline is timed on (default 2)")
    args = ap.parse_args()
    prepare_process(1)  # one thread; freed memory kept for reuse, as in the pipeline

    label, periods = benchmark_driver(args.data, args.synthetic_path)
    lengths = [len(p) for p in periods]
    print(f"data: {label}: {len(periods)} periods, {np.mean(lengths) / 10:.1f} s mean "
          f"({min(lengths) / 10:.1f}-{max(lengths) / 10:.1f} s)")
    print(f"machine: {os.cpu_count()} CPUs, torch {torch.__version__}, 1 thread per process")

    base = IDMConfig(lockstep=args.lockstep)
    full = {}
    for w in [int(x) for x in args.workers.split(",")]:
        cfg = replace(base, workers=w)
        t = time.perf_counter()
        best, runs = calibrate(periods, cfg, args.seed, progress=False)
        full[w] = (time.perf_counter() - t, best, runs)
        gens = [r.generations for r in runs]
        print(f"full calibration, workers={w}: {full[w][0]:.1f} s for {cfg.runs} runs, {sum(gens)} generations "
              f"(per run {min(gens)}-{max(gens)}), best spacing RMSPE {best.spacing_rmspe:.4f}, "
              f"{best.collisions} collisions")
    first = next(iter(full.values()))
    same = all(np.array_equal(a.params, b.params) for v in full.values() for a, b in zip(v[2], first[2]))
    print(f"identical results for every worker count: {same}")
    total_gens = sum(r.generations for r in first[2])

    # Per-generation cost of the fitness evaluation, ours against the baselines, same populations.
    rng = np.random.default_rng(args.seed)
    lo, hi = np.asarray(base.lower), np.asarray(base.upper)
    n = base.population
    pops = [lo + (hi - lo) * rng.random((n * base.lockstep, 6)) for _ in range(args.baseline_generations)]
    batch = PeriodBatch.from_periods(periods, dtype=torch.float32)
    obs = simulator.broadcast_batch(batch, n)

    def per_300(objective):
        return lambda X: [objective(X[i:i + n]) for i in range(0, len(X), n)]

    def loop(X):
        for x in X[:n]:
            roll = simulator.simulate(IDMPolicy(torch.as_tensor(x[None], dtype=torch.float32)), batch)
            pooled_rmspe(roll.spacing, roll.observed.spacing, roll.mask)

    def list_and_stack(X):
        for i in range(0, len(X), n):
            with torch.no_grad():
                roll = simulator._simulate_autograd(IDMPolicy(torch.as_tensor(X[i:i + n], dtype=torch.float32)),
                                                    obs, 0.1)
            pooled_rmspe(roll.spacing, roll.observed.spacing, roll.mask)

    k = base.lockstep
    ours = per_generation_seconds(SpacingObjective(periods, base), pops) / k
    rows = [(f"ours: {k} x 300 per evaluation, length groups", ours),
            ("ours, one population (300) per evaluation", per_generation_seconds(
                per_300(SpacingObjective(periods, replace(base, lockstep=1))), pops) / k),
            ("  ... and one padded batch (no length groups)", per_generation_seconds(
                per_300(SpacingObjective(periods, replace(base, lockstep=1, bucket_overhead=-1))), pops) / k),
            ("batched 300, padded, list-and-stack simulator", per_generation_seconds(list_and_stack, pops) / k),
            ("loop: one simulator call per parameter set", per_generation_seconds(loop, pops[:1]))]

    t1 = full[min(full)][0]
    overhead = max(0.0, t1 - total_gens * ours)  # pymoo's own work, the same for every fitness evaluation
    print(f"\nfitness evaluation per generation of {n}, 1 process; extrapolated to the {total_gens} generations "
          f"above plus {overhead:.1f} s of GA bookkeeping:")
    print(f"  {'method':<48} {'s/gen':>8} {'full calib. s':>14} {'vs ours':>8}")
    for name, sec in rows:
        print(f"  {name:<48} {sec:8.4f} {overhead + total_gens * sec:14.1f} {sec / ours:7.1f}x")
    print(f"\ntarget: one driver's full calibration under {TARGET_S:.0f} s")
    for w, (t, _, _) in full.items():
        verdict = "meets" if t <= TARGET_S else "misses"
        print(f"  workers={w}: {t:.1f} s = {t / TARGET_S:.2f} x target ({verdict} it)")


if __name__ == "__main__":
    main()
