"""Learning-phase speed of the reaction-time DDPG variants (DDPGvRT / DDPGsRT shapes: 10 states of
history, 100 hidden units, minibatch 256, K = 20 agents in lockstep; ``--history 1 --hidden 30``
for DDPGv / DDPGs), with glibc's default
allocator settings against the pipeline's (``carfollow.runtime.keep_freed_memory``), side by side.

    python experiments/bench_ddpg_rt.py             # 3 interleaved repeats
    python experiments/bench_ddpg_rt.py --quick     # 1 repeat, shorter episode
    python experiments/bench_ddpg_rt.py --data reports/full/data/synthetic-d20-p100-s0/dataset.parquet \
        --periods 8                                 # real periods: 8 calibration periods of 20 drivers

Each measurement runs in a fresh process (allocator settings cannot be undone in-process), one
thread, subnormals flushed as in training. What is timed: one learning episode after replay start
(every agent-step is an environment step plus a DDPG update). Printed per setting: agent-steps per
second, the process's user and system CPU seconds and its minor page faults, and the ratio.
The two settings must give bitwise-identical parameters (the allocator does no arithmetic);
the script checks that.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_periods(data: str | None, periods: int, length: int) -> list:
    """K = 20 agents' periods: the first ``periods`` calibration periods of each of the first 20
    drivers of ``data``, or deterministic stand-ins of ``length`` samples."""
    from bench_ddpg import synthetic_periods

    from carfollow.data import load_dataset

    if not data:
        return [p for k in range(20) for p in synthetic_periods(f"d{k}", periods, length, k)]
    ds = load_dataset(data)
    if len(ds.drivers) < 20:
        sys.exit(f"{data}: {len(ds.drivers)} drivers; the benchmark needs 20")
    return [p for d in ds.drivers[:20] for p in ds.select(d, split="calibration").periods[:periods]]


def measure(keep: bool, periods: int, length: int, data: str | None, history: int, hidden: int) -> dict:
    """Runs in the child process."""
    import resource
    import time

    import torch

    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "experiments"))
    from carfollow.data import Dataset
    from carfollow.models.ddpg.config import DDPGConfig
    from carfollow.models.ddpg.trainer import BatchTrainer
    from carfollow.runtime import keep_freed_memory, set_threads

    set_threads(1)
    kept = keep_freed_memory() if keep else False
    ds = Dataset(load_periods(data, periods, length))
    drivers = ds.drivers
    K = len(drivers)
    replay_start = 300
    cfg = DDPGConfig(name="rt", history=history, hidden=hidden, episodes=2, replay_start=replay_start,
                     max_agents_per_batch=K, selection="last")
    # every period trained on (no selection slice), as the benchmark was first measured
    trainer = BatchTrainer(cfg, drivers, ds, 0, Path(os.devnull), progress=False, holdout=0.0)
    torch.set_flush_denormal(True)
    trainer._run_episode()  # fills the memory past replay start; updates begin
    r0, t0, c0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter(), time.process_time()
    stats = trainer._run_episode()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    steps = int(stats["steps"].sum())
    return {"kept": kept, "agent_steps": steps, "rate": steps / wall, "cpu_rate": steps / cpu,
            "user_s": r1.ru_utime - r0.ru_utime, "sys_s": r1.ru_stime - r0.ru_stime,
            "faults": r1.ru_minflt - r0.ru_minflt,
            "checksum": hashlib.sha256(trainer.learner.params.numpy().tobytes()).hexdigest()}


def child(keep: bool, periods: int, length: int, data: str | None, history: int, hidden: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, __file__, "--child", "keep" if keep else "default",
                          "--periods", str(periods), "--length", str(length), "--history", str(history),
                          "--hidden", str(hidden)] + (["--data", data] if data else []),
                         check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int)
    ap.add_argument("--child", choices=["keep", "default"], help=argparse.SUPPRESS)
    ap.add_argument("--periods", type=int, default=4, help="periods per agent (default 4)")
    ap.add_argument("--length", type=int, default=401, help="samples per stand-in period (default 401)")
    ap.add_argument("--history", type=int, default=10, help="states the actor reads (default 10: the RT variants)")
    ap.add_argument("--hidden", type=int, default=100, help="hidden units (default 100: the RT variants; DDPGv: 30)")
    ap.add_argument("--data", help="a dataset with >= 20 drivers to take the periods from (default: stand-ins)")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.child == "keep", args.periods, args.length, args.data, args.history, args.hidden)))
        return
    repeats = args.repeats or (1 if args.quick else 3)
    periods = 2 if args.quick else args.periods
    runs: dict[str, list[dict]] = {"glibc defaults": [], "freed memory kept": []}
    for r in range(repeats):
        runs["glibc defaults"].append(child(False, periods, args.length, args.data, args.history, args.hidden))
        runs["freed memory kept"].append(child(True, periods, args.length, args.data, args.history, args.hidden))
        print(f"repeat {r + 1}/{repeats}: " + ", ".join(f"{k} {v[-1]['rate']:.0f}/s" for k, v in runs.items()),
              flush=True)
    what = f"{args.data}, {periods} calibration periods per driver" if args.data else "stand-in periods"
    print(f"\nhistory {args.history}, {args.hidden} hidden units, K = 20, {what}, one learning episode of {runs['glibc defaults'][0]['agent_steps']} "
          f"agent-steps, median of {repeats}:\n")
    print(f"{'allocator':20s} {'agent-steps/s':>14s} {'per CPU-s':>10s} {'user s':>7s} {'sys s':>6s} {'faults':>10s}")
    med = {}
    for name, rs in runs.items():
        med[name] = {k: statistics.median(r[k] for r in rs) for k in ("rate", "cpu_rate", "user_s", "sys_s", "faults")}
        m = med[name]
        print(f"{name:20s} {m['rate']:14.0f} {m['cpu_rate']:10.0f} {m['user_s']:7.2f} {m['sys_s']:6.2f} "
              f"{m['faults']:10.0f}")
    ratio = med["freed memory kept"]["rate"] / med["glibc defaults"]["rate"]
    print(f"\nspeed-up from keeping freed memory: {ratio:.2f}x wall, "
          f"{med['freed memory kept']['cpu_rate'] / med['glibc defaults']['cpu_rate']:.2f}x per CPU-second")
    sums = {r["checksum"] for rs in runs.values() for r in rs}
    if len(sums) != 1:
        sys.exit(f"parameters differ between runs: {sorted(sums)}")
    print("parameters bitwise identical across settings: yes")


if __name__ == "__main__":
    main()
