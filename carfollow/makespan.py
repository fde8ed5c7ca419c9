"""What a reproduce run would take on N cores: list scheduling over measured job costs.

    python -m carfollow.makespan reports/full                       # the run's own jobs, as they ran
    python -m carfollow.makespan reports/full --seeds 3 --drivers-per-job 1 --cores 2 8 32 128 256
    python -m carfollow.makespan --jobs experiments/full_run3_jobs.csv --seeds 3 --drivers-per-job 1

A job's cost is its measured fit time (``fit_seconds_all`` of its ``metrics.json``: every
invocation of a resumed job), one core each (``threads=1``). To plan another layout, a batched job
(DDPG, NNa, RNN: ``driver=all``) is taken to cost the same per agent (driver x seed) whatever the
agents it holds: the lockstep trainer's time grows about linearly with its agents at the sizes of a
paper run (experiments/bench_lockstep.py: 60 agents cost 0.95-1 x three trainers of 20), so the
per-agent cost is the measured job's time over its agents. That is optimistic for jobs of very few
agents (one agent alone costs 2-3x its share of a trainer of 20, same benchmark): give
``--small-job-factor`` to charge it. A per-driver job (IDM, Loess) is one job per driver and seed
(Loess, seed-free: per driver) at its measured time. The jobs are assigned longest first to the
core that frees first (LPT list scheduling; within 4/3 of the optimum), the calibrate stage's wall
time is the last core's finish, and the stages after it (validate, floors, compare, adapt,
report: ``stages/timings.json``) run after it on the command's machine. The critical path is the
longest job plus those stages: no number of cores goes below it.
"""

from __future__ import annotations

import argparse
import csv
import heapq
import json
import math
from dataclasses import dataclass
from pathlib import Path

#: Kinds whose jobs batch their drivers (``driver=all``) and can be split by ``drivers_per_job``.
BATCHED = ("ddpg", "nna", "rnn")
#: Kinds that do not depend on the seed: fitted once whatever the number of seeds.
SEED_FREE = ("loess", "zero")
#: Stages of the pipeline that run after the calibration sweeps, on the command's machine.
AFTER_CALIBRATE = ("validate", "floors", "compare", "adapt", "report")
BEFORE_CALIBRATE = ("data", "describe")


@dataclass(frozen=True)
class JobCost:
    """A measured job: ``seconds`` of fit time for ``drivers`` x ``seeds`` agents of ``model``."""

    model: str
    kind: str
    drivers: int
    seeds: int
    seconds: float

    @property
    def batched(self) -> bool:
        return self.kind in BATCHED


def read_report(folder: Path) -> tuple[list[JobCost], dict[str, float]]:
    """Every job of a reproduce run's ``runs/`` (its ``metrics.json``) and the stage times of its
    ledger (``stages/timings.json``, all invocations summed; empty when absent). The jobs are in
    folder order, so a per-driver kind's jobs come seed by seed."""
    folder = Path(folder)
    jobs = []
    for path in sorted((folder / "runs").rglob("metrics.json")):
        if path.parent.name.startswith("seed-") and path.parent.parent.name.startswith("seeds-"):
            continue  # a seed's share of a job of several seeds: the job's own file counts it
        m = json.loads(path.read_text())
        seeds = len(m.get("seeds") or [None])
        first = m if "per_seed" not in m else next(iter(m["per_seed"].values()))
        seconds = sum(float(r.get("fit_seconds_all", r["fit_seconds"])) for r in m.get("per_seed", {}).values()) \
            if "per_seed" in m else float(m.get("fit_seconds_all", m["fit_seconds"]))
        jobs.append(JobCost(m["model"], m["kind"], int(first.get("fit_drivers", len(first["drivers"]))), seeds, seconds))
    if not jobs:
        raise FileNotFoundError(f"{folder}: no job's metrics.json under runs/ (a reproduce run's folder?)")
    return jobs, read_stages(folder / "stages" / "timings.json")


def run_seeds(folder: Path) -> int:
    """The seeds of a reproduce run (its ``stages/run.json`` settings; 1 when it does not say)."""
    path = Path(folder) / "stages" / "run.json"
    if path.exists():
        seeds = json.loads(path.read_text()).get("settings", {}).get("seeds")
        if seeds:
            return len(seeds)
    return 1


def read_stages(path: Path) -> dict[str, float]:
    if not Path(path).exists():
        return {}
    ledger = json.loads(Path(path).read_text())
    return {k: float(v) for k, v in ledger.get("seconds", ledger).items() if isinstance(v, (int, float))}


def read_jobs_csv(path: Path) -> tuple[list[JobCost], dict[str, float]]:
    """Job costs written by hand (``model,kind,drivers,seeds,seconds``; ``#`` lines are comments), and
    the stages as rows of kind ``stage`` (``model`` is the stage's name, ``seconds`` its time)."""
    rows = [r for r in csv.DictReader(line for line in Path(path).read_text().splitlines()
                                      if line.strip() and not line.lstrip().startswith("#"))]
    jobs = [JobCost(r["model"], r["kind"], int(r["drivers"]), int(r["seeds"]), float(r["seconds"]))
            for r in rows if r["kind"] != "stage"]
    return jobs, {r["model"]: float(r["seconds"]) for r in rows if r["kind"] == "stage"}


def plan(measured: list[JobCost], measured_seeds: int = 1, seeds: int | None = None, drivers_per_job: int = 0,
         small_job_factor: float = 1.0) -> list[tuple[str, float]]:
    """The jobs of a run with ``seeds`` seeds (None: as measured) and batched kinds split into
    blocks of ``drivers_per_job`` drivers (0: one job per model with every seed, the local default),
    as (label, seconds), from jobs measured in a run of ``measured_seeds`` seeds. A block of fewer
    agents than the measured job is charged ``small_job_factor`` times the per-agent cost when it
    holds one agent, interpolated in log(agents) up to the measured size (1: linear). A per-driver
    kind's jobs are the first measured seed's, once per planned seed (seed-free kinds: once)."""
    seeds = measured_seeds if seeds is None else seeds
    by_model: dict[str, list[JobCost]] = {}
    for j in measured:
        by_model.setdefault(j.model, []).append(j)
    out = []
    for model, js in by_model.items():
        if js[0].batched:
            agents = sum(j.drivers * j.seeds for j in js)
            drivers = agents // measured_seeds
            per_agent = sum(j.seconds for j in js) / agents
            measured_size = max(j.drivers * j.seeds for j in js)
            if drivers_per_job > 0:
                sizes = [min(drivers_per_job, drivers - b * drivers_per_job)
                         for b in range(math.ceil(drivers / drivers_per_job))]
                out += [(f"{model} seed {s} block {b}", size * per_agent * _small(size, measured_size, small_job_factor))
                        for s in range(seeds) for b, size in enumerate(sizes)]
            else:
                out.append((f"{model} (all {drivers} drivers x {seeds} seed(s))", drivers * seeds * per_agent))
        else:
            seed_free = js[0].kind in SEED_FREE
            first = js if seed_free else js[:max(1, len(js) // measured_seeds)]
            out += [(f"{model} job {i} seed {s}", j.seconds) for s in range(1 if seed_free else seeds)
                    for i, j in enumerate(first)]
    return out


def _small(size: int, measured: int, factor: float) -> float:
    if factor == 1.0 or size >= measured or measured <= 1:
        return 1.0
    return 1.0 + (factor - 1.0) * (1.0 - math.log(size) / math.log(measured))


def lpt(jobs: list[tuple[str, float]], cores: int) -> float:
    """Makespan of the jobs on ``cores`` identical cores, longest first to the first free core."""
    finish = [0.0] * max(1, min(cores, len(jobs) or 1))
    heapq.heapify(finish)
    for _, seconds in sorted(jobs, key=lambda j: -j[1]):
        heapq.heappush(finish, heapq.heappop(finish) + seconds)
    return max(finish)


def table(jobs: list[tuple[str, float]], stages: dict[str, float], cores: list[int]) -> list[dict]:
    before = sum(stages.get(s, 0.0) for s in BEFORE_CALIBRATE)
    after = sum(stages.get(s, 0.0) for s in AFTER_CALIBRATE)
    work = sum(s for _, s in jobs)
    longest = max(jobs, key=lambda j: j[1])
    rows = []
    for n in cores:
        calibrate = lpt(jobs, n)
        rows.append({"cores": n, "calibrate_s": calibrate, "total_s": before + calibrate + after,
                     "utilisation": work / (n * calibrate) if calibrate else 0.0})
    rows.append({"cores": math.inf, "calibrate_s": longest[1], "total_s": before + longest[1] + after,
                 "utilisation": float("nan"), "longest_job": longest[0]})
    return rows


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600} h {s % 3600 // 60:02d} min" if s >= 3600 else f"{s // 60} min {s % 60:02d} s"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m carfollow.makespan", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("report", nargs="?", help="a reproduce run's folder (its runs/ and stages/timings.json)")
    ap.add_argument("--jobs", help="job costs as CSV (model,kind,drivers,seeds,seconds) instead of a report")
    ap.add_argument("--seeds", type=int, help="plan this many seeds (default: as measured)")
    ap.add_argument("--measured-seeds", type=int,
                    help="seeds of the measured run (default: the report's stages/run.json; 1 for --jobs)")
    ap.add_argument("--drivers-per-job", type=int, default=0, help="split batched kinds into jobs of this many drivers")
    ap.add_argument("--small-job-factor", type=float, default=1.0,
                    help="cost per agent of a one-agent job relative to the measured job's (default 1: linear)")
    ap.add_argument("--cores", type=int, nargs="+", default=[2, 8, 32, 128, 256])
    args = ap.parse_args(argv)
    if bool(args.report) == bool(args.jobs):
        ap.error("give a report folder or --jobs FILE.csv")
    measured, stages = read_jobs_csv(Path(args.jobs)) if args.jobs else read_report(Path(args.report))
    n_measured = args.measured_seeds or (run_seeds(Path(args.report)) if args.report else 1)
    jobs = plan(measured, n_measured, args.seeds, args.drivers_per_job, args.small_job_factor)
    rows = table(jobs, stages, args.cores)
    work = sum(s for _, s in jobs)
    print(f"{len(jobs)} calibration jobs, {_hms(work)} of work (one core each); "
          f"stages before/after the sweeps: {_hms(sum(stages.get(s, 0) for s in BEFORE_CALIBRATE))} / "
          f"{_hms(sum(stages.get(s, 0) for s in AFTER_CALIBRATE))}\n")
    print(f"{'cores':>6s} {'calibrate':>14s} {'whole run':>14s} {'core use':>9s}")
    for r in rows:
        cores = "inf" if math.isinf(r["cores"]) else str(r["cores"])
        use = "-" if math.isnan(r["utilisation"]) else f"{100 * r['utilisation']:.0f} %"
        print(f"{cores:>6s} {_hms(r['calibrate_s']):>14s} {_hms(r['total_s']):>14s} {use:>9s}")
    print(f"\ncritical path: the longest job, {rows[-1]['longest_job']} ({_hms(rows[-1]['calibrate_s'])}), "
          "then the stages after the sweeps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
