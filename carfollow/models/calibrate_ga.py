"""Calibrating the IDM by a genetic algorithm on spacing RMSPE (paper section 5.3).

The paper used MATLAB's GA toolbox: population 300, at most 300 generations, stop after 100
stall generations, 12 independent runs per driver, the best parameter set kept. Here the GA is
pymoo's (tournament selection, SBX crossover, polynomial mutation, elitist (mu + lambda)
survival), driven through its ask-and-tell interface so that a generation's whole population
(or those of several runs advancing in lockstep) is simulated batched, as the model dimension M
of :func:`carfollow.sim.simulate`: one call per group of similar-length periods instead of one
per parameter set, scored by Eq. 5 pooled over all calibration periods (the squared-error sums
of :func:`carfollow.sim.metrics.squared_error_sum`). Speed: ``experiments/bench_idm.py``; choices: ``docs/baselines.md``.
"""

from __future__ import annotations

import ctypes
import logging
import math
import multiprocessing as mp
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field

import numpy as np
import torch
from pymoo.algorithms.soo.nonconvex.ga import GA
from pymoo.core.duplicate import DuplicateElimination
from pymoo.core.evaluator import Evaluator
from pymoo.core.problem import Problem
from pymoo.operators.crossover.sbx import SBX
from pymoo.operators.mutation.pm import PM
from pymoo.problems.static import StaticProblem
from tqdm.auto import tqdm

from ..data.dataset import Period, PeriodBatch
from ..progress import RateLog
from ..sim.metrics import squared_error_sum
from ..sim.simulator import simulate
from .checkpoint import save_checkpoint
from .idm_law import PARAM_NAMES, IDMConfig, params_at_bounds, policy_from_config
from .registry import FitTask, driver_seed

log = logging.getLogger(__name__)

#: Fitness given to a parameter set whose simulation produced NaN/inf (cannot happen with the
#: guards, kept so that one bad set can never poison the GA's ranking).
INVALID_FITNESS = 1e6


def length_buckets(lengths: Sequence[int], overhead: float) -> list[list[int]]:
    """Group periods by length so that padding each group to its longest wastes little.

    A simulator call costs about ``T_max x (periods + overhead)`` (``overhead``: the fixed cost of
    a step, in periods); the grouping of the length-sorted periods minimising the sum is found by
    dynamic programming. Returns lists of indices into ``lengths``, longest group first.
    """
    order = sorted(range(len(lengths)), key=lambda i: -lengths[i])
    n = len(order)
    best = [0.0] + [math.inf] * n  # best[j]: cost of the first j (longest) periods
    cut = [0] * (n + 1)
    for j in range(1, n + 1):
        for i in range(j):  # group order[i:j], padded to lengths[order[i]]
            c = best[i] + lengths[order[i]] * (j - i + overhead)
            if c < best[j]:
                best[j], cut[j] = c, i
    groups, j = [], n
    while j > 0:
        groups.append(order[cut[j]:j])
        j = cut[j]
    return groups[::-1]


class SpacingObjective:
    """Fitness of N parameter sets on fixed periods: pooled spacing RMSPE (Eq. 5) + collision penalty.

    The periods are simulated in groups of similar length (each group padded only to its own
    longest period) and in chunks of parameter sets (:attr:`IDMConfig.step_elements`); Eq. 5's
    squared-error sum (:func:`carfollow.sim.metrics.squared_error_sum`) is accumulated over the
    groups and divided by the summed squared observations of all calibration samples, so the
    RMSPE is pooled over every calibration sample at once, as :func:`pooled_rmspe` defines it,
    except that this denominator keeps the t = 0 samples the metric leaves out (kept so that the
    GA's fitness, and so every calibrated IDM, stayed bit for bit what it was when the metric
    changed; a constant factor per driver, docs/deviations.md "Metrics").
    """

    def __init__(self, periods: Sequence[Period], cfg: IDMConfig, device: str | torch.device = "cpu"):
        periods = list(periods)
        if not periods:
            raise ValueError("IDM calibration needs at least one calibration period")
        self.cfg = cfg
        # where the populations are simulated; the GA itself (pymoo, numpy) and the fitness
        # sums stay on the CPU
        self.device = torch.device(device)
        self.dtype = {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]
        groups = length_buckets([len(p) for p in periods], cfg.bucket_overhead) if cfg.bucket_overhead >= 0 \
            else [list(range(len(periods)))]
        self.buckets = []  # (batch, T, P, models per call)
        observed = 0.0
        for g in groups:
            batch = PeriodBatch.from_periods([periods[i] for i in g], dtype=self.dtype)
            P, T = batch.v_leader.shape
            chunk = max(1, min(int(cfg.step_elements) // P, int(cfg.max_elements) // (P * T)))
            observed += float((batch.spacing.double() ** 2 * batch.mask).sum())  # on the CPU, whatever the device
            if self.device.type != "cpu":
                batch = batch.to(device=self.device)
            self.buckets.append((batch, T, P, chunk))
        self.observed = observed  # Eq. 5's denominator
        self.evaluations = 0

    def __call__(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``X`` (N, 6) -> fitness (N,), spacing RMSPE (N,), collided periods (N,)."""
        N = len(X)
        params = torch.as_tensor(np.asarray(X), dtype=self.dtype, device=self.device)
        error = torch.zeros(N, dtype=torch.float64)
        collisions = torch.zeros(N, dtype=torch.long)
        for batch, _, _, chunk in self.buckets:
            size = math.ceil(N / math.ceil(N / chunk))  # even chunks: 300 -> 150 + 150
            for i in range(0, N, size):
                part = params[i:i + size]
                roll = simulate(policy_from_config(part, self.cfg), batch, n_models=len(part))
                error[i:i + size] += squared_error_sum(roll.spacing, batch.spacing, batch.mask).double().cpu()
                collisions[i:i + size] += (roll.collided & (batch.lengths > 0)).sum(dim=-1).cpu()
        rmspe = torch.sqrt(error / max(self.observed, 1e-300)).numpy()
        coll = collisions.numpy()
        self.evaluations += N
        fitness = rmspe + self.cfg.collision_penalty * coll
        fitness = np.where(np.isfinite(fitness), fitness, INVALID_FITNESS)
        return fitness, rmspe, coll


@dataclass
class RunResult:
    seed: int
    params: np.ndarray
    fitness: float
    spacing_rmspe: float
    collisions: int
    generations: int
    history: list[float] = field(default_factory=list)
    """Best fitness after each generation."""
    rmspe_history: list[float] = field(default_factory=list)
    """Spacing RMSPE of that best after each generation."""

    def as_dict(self) -> dict:
        return {"seed": self.seed, "params": [float(x) for x in self.params], "fitness": self.fitness,
                "spacing_rmspe": self.spacing_rmspe, "collisions": self.collisions,
                "generations": self.generations}


class ExactDuplicateElimination(DuplicateElimination):
    """pymoo's default duplicate test (distance <= 1e-16: identical rows) by hashing the rows.

    Same decisions (the first of identical rows is kept), but O(n) instead of the default's
    O(n^2) distance matrices, which cost about as much as a generation's simulation at population 300.
    """

    def _do(self, pop, other, is_duplicate):
        X = np.ascontiguousarray(pop.get("X"), dtype=float) + 0.0  # + 0.0 turns -0.0 into 0.0
        if other is None:
            seen: set[bytes] = set()
            for i, row in enumerate(X):
                key = row.tobytes()
                is_duplicate[i] = key in seen
                seen.add(key)
        else:
            known = {row.tobytes() for row in np.ascontiguousarray(other.get("X"), dtype=float) + 0.0}
            for i, row in enumerate(X):
                is_duplicate[i] = row.tobytes() in known
        return is_duplicate


def check_config(cfg: IDMConfig) -> None:
    if len(cfg.lower) != len(PARAM_NAMES) or len(cfg.upper) != len(PARAM_NAMES):
        raise ValueError(f"IDM bounds must have {len(PARAM_NAMES)} entries {PARAM_NAMES}")
    xl, xu = np.asarray(cfg.lower, dtype=float), np.asarray(cfg.upper, dtype=float)
    if not (xl > 0).all() or not (xu > xl).all():
        raise ValueError(f"IDM bounds must satisfy 0 < lower < upper, got lower={cfg.lower} upper={cfg.upper}")
    if not 0.0 <= cfg.bound_margin < 0.5:
        raise ValueError(f"idm.bound_margin must be in [0, 0.5), got {cfg.bound_margin}")
    for key, least in (("population", 2), ("max_generations", 1), ("stall_generations", 1), ("runs", 1),
                       ("lockstep", 1), ("workers", 1)):
        if getattr(cfg, key) < least:
            raise ValueError(f"idm.{key} must be at least {least}, got {getattr(cfg, key)}")
    if cfg.dtype not in ("float32", "float64"):
        raise ValueError(f"idm.dtype must be float32 or float64, got {cfg.dtype!r}")


class _Run:
    """One GA run's state between generations."""

    def __init__(self, cfg: IDMConfig, problem: Problem, seed: int):
        self.algorithm = GA(pop_size=cfg.population, eliminate_duplicates=ExactDuplicateElimination(),
                            crossover=SBX(prob=cfg.crossover_prob, eta=cfg.crossover_eta),
                            mutation=PM(eta=cfg.mutation_eta), seed=seed)
        self.algorithm.setup(problem, termination=("n_gen", cfg.max_generations), verbose=False)
        self.best = RunResult(seed, np.full(len(PARAM_NAMES), np.nan), np.inf, np.inf, -1, 0)
        self.active = True


def stalled(history: Sequence[float], window: int, tolerance: float) -> bool:
    """MATLAB ga's stall test, as its ``isItTimeToStop`` computes it, on the best fitness after each
    generation: once more than ``window`` generations ran, the run stops when

        (1 / W) * sum_{i=1..W} 0.5^(W - i) * |f_i - f_{i-1}| / (|f_{i-1}| + 1)  <=  tolerance

    over the last ``W + 1 = window + 1`` bests ``f_0 .. f_W``. The weights halve with each
    generation of age, so the test is dominated by the last few generations' improvement; the
    window sets the minimum run length and the averaging divisor. MATLAB's other stall rule (no
    improvement at all for more than ``window`` generations) is implied: the sum is then 0.
    ``history`` starts with the initial population (generation 1 here, as for
    ``max_generations``; MATLAB counts it as generation 0), so the earliest stop comes one
    generation of offspring before MATLAB's.
    """
    if len(history) <= window:
        return False
    recent = history[-(window + 1):]
    change = sum(0.5 ** (window - i) * abs(recent[i] - recent[i - 1]) / (abs(recent[i - 1]) + 1.0)
                 for i in range(1, window + 1))
    return change / window <= tolerance


def run_group(periods: Sequence[Period], cfg: IDMConfig, seeds: Sequence[int], on_generation=None,
              device: str | torch.device = "cpu") -> list[RunResult]:
    """Advance one GA per seed in lockstep, every generation's populations in one simulator call.

    A run stops after ``cfg.max_generations``, or once MATLAB's stall test (:func:`stalled`, window
    ``cfg.stall_generations``, tolerance ``cfg.stall_tolerance``) says its best fitness has stopped
    changing; its result depends on its seed and the data only.
    ``on_generation(n_runs_advanced, stopped_early_by)`` is called after each generation.
    """
    if cfg.retain_memory:
        retain_freed_memory()
    objective = SpacingObjective(periods, cfg, device)
    problem = Problem(n_var=len(PARAM_NAMES), n_obj=1, xl=np.asarray(cfg.lower, float),
                      xu=np.asarray(cfg.upper, float))
    runs = [_Run(cfg, problem, s) for s in seeds]
    for gen in range(1, cfg.max_generations + 1):
        asked = []
        for r in runs:
            if not r.active:
                continue
            pop = r.algorithm.ask()
            if pop is None or len(pop) == 0:  # pymoo could not breed new unique offspring: converged
                r.active = False
            else:
                asked.append((r, pop, pop.get("X")))
        if not asked:
            break
        F, rmspe, coll = objective(np.concatenate([X for _, _, X in asked]))
        offset, saved = 0, 0
        for r, pop, X in asked:
            f, e, c = (a[offset:offset + len(X)] for a in (F, rmspe, coll))
            offset += len(X)
            Evaluator().eval(StaticProblem(problem, F=f[:, None]), pop)
            r.algorithm.tell(infills=pop)
            i = int(np.argmin(f))
            b = r.best
            if f[i] < b.fitness:
                b.params, b.fitness, b.spacing_rmspe, b.collisions = X[i].copy(), float(f[i]), float(e[i]), int(c[i])
            b.generations = gen
            b.history.append(b.fitness)
            b.rmspe_history.append(b.spacing_rmspe)
            if stalled(b.history, cfg.stall_generations, cfg.stall_tolerance):
                r.active = False
                saved += cfg.max_generations - gen
        if on_generation is not None:
            on_generation(len(asked), saved)
    return [r.best for r in runs]


def _init_worker() -> None:
    torch.set_num_threads(1)


def retain_freed_memory() -> bool:
    """Serve large allocations from glibc's heap and never trim it (see IDMConfig.retain_memory)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # <malloc.h>
    return bool(libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 31))


def calibrate(periods: Sequence[Period], cfg: IDMConfig, seed: int, progress: bool = False,
              desc: str = "idm", device: str | torch.device = "cpu") -> tuple[RunResult, list[RunResult]]:
    """Run ``cfg.runs`` independent GAs (seeds ``seed + r``); return the best run and all runs.

    Runs advance ``cfg.lockstep`` at a time; with ``cfg.workers > 1`` those groups run in
    parallel processes. Neither setting changes any result. ``device``: where the populations'
    rollouts run (the GA's own arithmetic is pymoo's, on the CPU).
    """
    device = str(device)  # a string travels to worker processes
    check_config(cfg)
    periods = list(periods)
    seeds = [seed + r for r in range(cfg.runs)]
    groups = [seeds[i:i + cfg.lockstep] for i in range(0, cfg.runs, cfg.lockstep)]
    results: list[RunResult] = []
    def best() -> str:
        return f"best fitness {min(r.fitness for r in results):.4f}" if results else ""

    if cfg.workers > 1 and len(groups) > 1:
        bar = tqdm(total=cfg.runs, desc=desc, unit="run", disable=not progress, leave=False)
        tick = RateLog(log, f"{desc}: GA", cfg.runs, "runs")
        with ProcessPoolExecutor(min(cfg.workers, len(groups)), mp_context=mp.get_context("spawn"),
                                 initializer=_init_worker) as pool:
            pending = {pool.submit(run_group, periods, cfg, g, None, device) for g in groups}
            while pending:  # woken at least every tick.every seconds to log, even while no group ends
                finished, pending = wait(pending, timeout=max(tick.every, 1.0), return_when=FIRST_COMPLETED)
                for done in finished:
                    group = done.result()
                    results.extend(group)
                    bar.update(len(group))
                    bar.set_postfix(best=f"{min(r.fitness for r in results):.4f}", refresh=False)
                tick(len(results), best)
    else:
        bar = tqdm(total=cfg.runs * cfg.max_generations, desc=desc, unit="gen", disable=not progress, leave=False)
        # run-generations: a run that stalls early takes the ones it leaves off the total
        tick = RateLog(log, f"{desc}: GA of {cfg.runs} run(s)", cfg.runs * cfg.max_generations, "run-generations",
                       upper_bound=True)
        advanced = 0

        def advance(n_runs: int, saved: int) -> None:
            nonlocal advanced
            bar.total -= saved
            bar.update(n_runs)
            tick.total -= saved
            advanced += n_runs
            tick(advanced, best)

        for g in groups:
            results.extend(run_group(periods, cfg, g, advance, device))
            bar.set_postfix(best=f"{min(r.fitness for r in results):.4f}", refresh=False)
    bar.close()
    results.sort(key=lambda r: r.seed)
    best = min(results, key=lambda r: r.fitness)
    return best, results


def pick_run(runs: Sequence[RunResult], holdout: Sequence[Period], cfg: IDMConfig,
             device: str | torch.device = "cpu") -> tuple[RunResult, dict | None]:
    """The run kept: with a selection slice, the one whose parameters have the lowest fitness (the
    same objective) on the slice, ties to the earlier run; without one, the lowest calibration
    fitness. Returns it and, with a slice, every run's slice fitness/RMSPE/collisions."""
    if not holdout or len(runs) < 2:
        return min(runs, key=lambda r: r.fitness), None
    fitness, rmspe, coll = SpacingObjective(holdout, cfg, device)(np.stack([r.params for r in runs]))
    k = int(np.argmin(fitness))
    return runs[k], {"fitness": fitness.tolist(), "spacing_rmspe": rmspe.tolist(), "collisions": coll.tolist(),
                     "kept_run": k}


def fit_idm(task: FitTask) -> dict:
    """Per driver: ``cfg.runs`` GA runs. With several runs the choice among them is a selection,
    so it follows the run's protocol: the GAs fit the calibration periods less the selection
    slice and the run best on the slice is kept (:mod:`carfollow.models.selection`); a single run
    selects nothing and fits every calibration period."""
    from torch.utils.tensorboard import SummaryWriter

    cfg: IDMConfig = task.model
    out, todo = task.pending()
    for driver in todo:
        periods, holdout = task.selection_split(driver)
        if cfg.runs < 2:
            periods, holdout = periods + holdout, []
        writer = SummaryWriter(str(task.log_dir / str(driver)))
        try:
            base = driver_seed(task.seed, driver)
            _, runs = calibrate(periods, cfg, base, task.progress, desc=f"idm {driver}", device=task.device)
            best, on_slice = pick_run(runs, holdout, cfg, task.device)
            for run in runs:
                for gen, (f, e) in enumerate(zip(run.history, run.rmspe_history), start=1):
                    writer.add_scalar(f"run{run.seed - base:02d}/best_fitness", f, gen)
                    writer.add_scalar(f"run{run.seed - base:02d}/best_spacing_rmspe", e, gen)
                writer.add_scalar("runs/final_fitness", run.fitness, run.seed - base)
            writer.add_text("config", f"```\n{task.config_yaml}\n```")
        finally:
            writer.close()
        log.info("%s: run %d of %d GA runs kept (%s): spacing RMSPE %.4f, %d collisions, params %s", driver,
                 best.seed - base, len(runs), "best on the selection slice" if on_slice else "best fitness",
                 best.spacing_rmspe, best.collisions,
                 ", ".join(f"{n}={x:.3f}" for n, x in zip(PARAM_NAMES, best.params)))
        at_bounds = params_at_bounds(best.params, cfg.lower, cfg.upper, cfg.bound_margin)
        for b in at_bounds:
            log.warning("%s: IDM parameter %s = %.4g ends at its %s bound %.4g (within %.0f %% of the range "
                        "%s..%s): the data may want a value outside the search box (model.lower / model.upper)",
                        driver, b["param"], b["value"], b["bound"], b["limit"], 100 * cfg.bound_margin,
                        cfg.lower[PARAM_NAMES.index(b["param"])], cfg.upper[PARAM_NAMES.index(b["param"])])
        state = {"params": torch.as_tensor(best.params, dtype=torch.float64).reshape(1, -1),
                 "min_spacing": float(cfg.min_spacing), "max_deceleration": float(cfg.max_deceleration)}
        out[driver] = save_checkpoint(task.checkpoint_path(driver), "idm", state, task.config_yaml, owner=task.owner(driver),
                                      param_names=list(PARAM_NAMES),
                                      fitness=best.fitness, spacing_rmspe=best.spacing_rmspe,
                                      collisions=best.collisions, runs=[r.as_dict() for r in runs],
                                      selection={"holdout_periods": len(holdout), "runs_on_slice": on_slice},
                                      selection_holdout=task.selection_holdout, seed=task.seed,
                                      diagnostics={"at_bounds": at_bounds})
    return out
