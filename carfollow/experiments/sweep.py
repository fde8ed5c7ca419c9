"""Launch calibration jobs as Hydra multirun sweeps of ``carfollow.train``.

A stage is one ``python -m carfollow.train -m ...`` call, so whatever launcher the user picks
(joblib on a laptop, submitit on SLURM) runs it; the pipeline only reads the jobs'
``metrics.json`` afterwards. Jobs that finished before are skipped by ``carfollow.train`` itself.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from omegaconf import OmegaConf

from ..config import seed_folder
from ..train import per_seed_results

log = logging.getLogger(__name__)


def data_overrides(data_cfg) -> list[str]:
    """The resolved ``data`` group as explicit overrides, so every job reads the same data."""
    d = OmegaConf.to_container(data_cfg, resolve=True)
    synth = d.pop("synth")
    out = [f"data.{k}={_value(v)}" for k, v in d.items()]
    out += [f"data.synth.{k}={_value(v)}" for k, v in synth.items()]
    return out


def _value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        # quote so that Hydra's override parser accepts paths with '=' ',' or spaces
        return "'" + v.replace("'", "\\'") + "'"
    return str(v)


@dataclass
class Job:
    model: str
    driver: str
    seeds: tuple[int, ...]
    """The seeds the job trains: one (``seed=<s>``) or several in one process (``seeds=[...]``)."""

    def __post_init__(self):
        self.seeds = (int(self.seeds),) if isinstance(self.seeds, int) else tuple(int(s) for s in self.seeds)

    def folder(self, runs: Path, data_name: str) -> Path:
        """Mirror of ``hydra.sweep.subdir`` in conf/train.yaml."""
        return runs / data_name / self.model / f"driver-{self.driver}" / seed_folder(self.seeds[0], self.seeds)


def tweaks_override(overrides) -> str:
    """``{ddpg: {episodes: 8}}`` as the override ``tweaks='{"ddpg": {"episodes": 8}}'`` (JSON is YAML)."""
    plain = OmegaConf.to_container(overrides, resolve=True) if not isinstance(overrides, dict) else overrides
    return f"tweaks={_value(json.dumps(plain or {}))}"


def seed_overrides(seeds, together: bool) -> list[str]:
    """``seeds=[0,1,2]`` (one job trains them all) when ``together``, else the sweep ``seed=0,1,2``."""
    seeds = [int(seeds)] if isinstance(seeds, int) else [int(s) for s in seeds]
    if together and len(seeds) > 1:
        return [f"seeds=[{','.join(map(str, seeds))}]"]
    return [f"seed={','.join(map(str, seeds))}"]


def run_sweep(models: list[str], drivers: list[str], seeds, runs: Path, data_cfg, launcher: str,
              overrides, threads: int = 1, progress: bool = True, extra: list[str] = (),
              env: dict | None = None, together: bool = False, selection_holdout: float | None = None) -> None:
    """One multirun over ``models`` x ``drivers`` x ``seeds`` (joined with commas, Hydra's sweep
    syntax; ``together``: the seeds in one job per model and driver); ``overrides`` are the
    per-kind model settings, ``selection_holdout`` the run's selection slice (every job the same),
    ``extra`` any further train overrides."""
    if not models:
        return
    holdout = [] if selection_holdout is None else [f"selection_holdout={float(selection_holdout)}"]
    cmd = [sys.executable, "-m", "carfollow.train", "-m",
           f"model={','.join(models)}", f"driver={','.join(drivers)}", *seed_overrides(seeds, together), *holdout,
           f"paths.root={_value(str(runs))}", f"threads={threads}", f"progress={str(progress).lower()}",
           f"hydra/launcher={launcher}", *data_overrides(data_cfg), tweaks_override(overrides), *extra]
    log.info("sweep: %s", " ".join(cmd[3:6]))
    log.debug("command: %s", " ".join(cmd))
    full_env = {**os.environ, "OMP_NUM_THREADS": str(threads), **(env or {})}
    run_in_group(cmd, full_env)


# Ends a sweep's process group when the process that started it dies without doing so itself
# (kill -9 leaves no chance to clean up): it polls its parent, as getppid() changes when the
# parent is gone, and exits on its own once the group is empty.
WATCHDOG = """import os, signal, sys, time
parent, group, grace = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
while os.getppid() == parent:
    time.sleep(0.2)
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        sys.exit(0)
for sig in (signal.SIGTERM, signal.SIGKILL):
    try:
        os.killpg(group, sig)
    except ProcessLookupError:
        break
    time.sleep(grace)
"""


def run_in_group(cmd: list[str], env: dict | None = None, grace: float = 10.0) -> None:
    """Run ``cmd`` in a process group of its own and wait for it. If the wait is interrupted
    (Ctrl-C, or SIGTERM turned into KeyboardInterrupt by the pipeline), the whole group is ended,
    not just ``cmd``: the joblib launcher's worker processes outlive a killed parent and would
    go on training, racing a resumed run for the same checkpoints. If this process is killed
    outright (``kill -9``), a watchdog process ends the group."""
    proc = subprocess.Popen(cmd, env=env, start_new_session=True)
    watchdog = subprocess.Popen([sys.executable, "-c", WATCHDOG, str(os.getpid()), str(proc.pid), str(grace)],
                                start_new_session=True, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    try:
        rc = proc.wait()
    except BaseException:
        stop_group(proc, grace)
        raise
    finally:
        watchdog.kill()
        watchdog.wait()
    if rc:
        raise subprocess.CalledProcessError(rc, cmd)


def stop_group(proc: subprocess.Popen, grace: float = 10.0) -> None:
    """SIGTERM to ``proc``'s process group, SIGKILL to whatever is left of it after ``grace`` s."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=grace)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        pass
    finally:  # the workers too, whether or not the leader is gone, even if a second Ctrl-C came
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def collect(jobs: list[Job], runs: Path, data_name: str) -> dict[str, dict]:
    """model -> {'kind', 'fit_seconds' (all jobs, all seeds), 'per_seed': {seed: {'drivers': {driver:
    {calibration, validation}}, 'checkpoints': {...}}}}, plus 'drivers' and 'checkpoints' of the
    first seed (in job order), 'fit_jobs' and 'fit_seconds_per_driver'.

    ``fit_seconds`` is the model's job-seconds: the sum over its jobs of each job's own fit time,
    every job counted once whatever the number of drivers (and seeds) it fits (a ``driver=all``
    job's time covers all its drivers together); ``fit_seconds_per_driver`` divides it by the
    drivers fitted."""
    out: dict[str, dict] = {}
    for job in jobs:
        path = job.folder(runs, data_name) / "metrics.json"
        if not path.exists():
            raise FileNotFoundError(f"{path}: the job {job} did not finish; see its log beside this path")
        for seed, m in per_seed_results(json.loads(path.read_text())).items():
            entry = out.setdefault(job.model, {"kind": m["kind"], "fit_seconds": 0.0, "fit_jobs": 0, "per_seed": {}})
            one = entry["per_seed"].setdefault(seed, {"drivers": {}, "checkpoints": {}, "diagnostics": {}})
            one["drivers"].update(m["drivers"])
            one["checkpoints"].update(m["checkpoints"])
            one["diagnostics"].update(m.get("diagnostics", {}))
            # over all the job's invocations where recorded (a job resumed after an interruption)
            entry["fit_seconds"] += m.get("fit_seconds_all", m["fit_seconds"])
        entry["fit_jobs"] += 1
    for entry in out.values():
        first = entry["per_seed"][next(iter(entry["per_seed"]))]
        entry["drivers"], entry["checkpoints"] = first["drivers"], first["checkpoints"]
        entry["diagnostics"] = first["diagnostics"]
        entry["fit_seconds_per_driver"] = entry["fit_seconds"] / max(len(entry["drivers"]), 1)
    return out
