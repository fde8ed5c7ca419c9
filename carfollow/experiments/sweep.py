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
    seed: int

    def folder(self, runs: Path, data_name: str) -> Path:
        """Mirror of ``hydra.sweep.subdir`` in conf/train.yaml."""
        return runs / data_name / self.model / f"driver-{self.driver}" / f"seed-{self.seed}"


def tweaks_override(overrides) -> str:
    """``{ddpg: {episodes: 8}}`` as the override ``tweaks='{"ddpg": {"episodes": 8}}'`` (JSON is YAML)."""
    plain = OmegaConf.to_container(overrides, resolve=True) if not isinstance(overrides, dict) else overrides
    return f"tweaks={_value(json.dumps(plain or {}))}"


def run_sweep(models: list[str], drivers: list[str], seed: int, runs: Path, data_cfg, launcher: str,
              overrides, threads: int = 1, progress: bool = True, extra: list[str] = (),
              env: dict | None = None) -> None:
    """One multirun over ``models`` x ``drivers`` (joined with commas, Hydra's sweep syntax);
    ``overrides`` are the per-kind model settings, ``extra`` any further train overrides."""
    if not models:
        return
    cmd = [sys.executable, "-m", "carfollow.train", "-m",
           f"model={','.join(models)}", f"driver={','.join(drivers)}", f"seed={seed}",
           f"paths.root={_value(str(runs))}", f"threads={threads}", f"progress={str(progress).lower()}",
           f"hydra/launcher={launcher}", *data_overrides(data_cfg), tweaks_override(overrides), *extra]
    log.info("sweep: %s", " ".join(cmd[3:6]))
    log.debug("command: %s", " ".join(cmd))
    full_env = {**os.environ, "OMP_NUM_THREADS": str(threads), **(env or {})}
    run_in_group(cmd, full_env)


def run_in_group(cmd: list[str], env: dict | None = None, grace: float = 10.0) -> None:
    """Run ``cmd`` in a process group of its own and wait for it. If the wait is interrupted
    (Ctrl-C, or SIGTERM turned into KeyboardInterrupt by the pipeline), the whole group is ended,
    not just ``cmd``: the joblib launcher's worker processes outlive a killed parent and would
    go on training, racing a resumed run for the same checkpoints."""
    proc = subprocess.Popen(cmd, env=env, start_new_session=True)
    try:
        rc = proc.wait()
    except BaseException:
        stop_group(proc, grace)
        raise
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
    """model -> {'drivers': {driver: {calibration, validation}}, 'checkpoints': {...}, 'fit_seconds': s,
    'fit_jobs': n, 'fit_seconds_per_driver': s}.

    ``fit_seconds`` is the model's job-seconds: the sum over its jobs of each job's own fit time,
    every job counted once whatever the number of drivers it fits (a ``driver=all`` job's time
    covers all its drivers together); ``fit_seconds_per_driver`` divides it by the drivers fitted."""
    out: dict[str, dict] = {}
    for job in jobs:
        path = job.folder(runs, data_name) / "metrics.json"
        if not path.exists():
            raise FileNotFoundError(f"{path}: the job {job} did not finish; see its log beside this path")
        m = json.loads(path.read_text())
        entry = out.setdefault(job.model, {"kind": m["kind"], "drivers": {}, "checkpoints": {}, "fit_seconds": 0.0,
                                           "fit_jobs": 0})
        entry["drivers"].update(m["drivers"])
        entry["checkpoints"].update(m["checkpoints"])
        entry.setdefault("diagnostics", {}).update(m.get("diagnostics", {}))
        # over all the job's invocations where recorded (a job resumed after an interruption)
        entry["fit_seconds"] += m.get("fit_seconds_all", m["fit_seconds"])
        entry["fit_jobs"] += 1
    for entry in out.values():
        entry["fit_seconds_per_driver"] = entry["fit_seconds"] / max(len(entry["drivers"]), 1)
    return out
