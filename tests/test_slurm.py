"""The calibration sweeps on a real SLURM scheduler: `python -m carfollow.reproduce launcher=slurm`.

Needs a cluster (`tools/slurm-cluster.sh start`, as .ci/run does; `make slurm-up`); every test here
skips, saying why, when `sinfo` finds none. The profile is the tiny one cut to two models (DDPGvRT, its
4 drivers split into two jobs of 2 with `drivers_per_job=2`, and the IDM, one job per driver: both kinds
of sweep) without the adaptivity stage, which runs in the pipeline's own process: six SLURM jobs, two
sbatch arrays submitted at once.

One SLURM run serves every test (the machine has two cores): its first DDPGvRT job (drivers block 0)
is cancelled with `scancel` once its first episode is saved, which fails the command, and the same
command is run again. The uncancelled run it is held against is the local launcher's, for the same
seed and unsplit: the split run's numbers must be the unsplit run's.
"""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from carfollow.errors import JobRefused
from carfollow.ledger import exclusive
from carfollow.reproduce import run as reproduce
from carfollow.train import CONF_DIR, slurm_job_id

from .tiny_numbers import flat

PROFILE = ["experiment=tiny", "seeds=[0]", "models=[ddpg_vrt,idm]", "adaptivity.n_drivers=0", "overrides.ddpg.episodes=4",
           "figure6_model=ddpg_vrt", "figure8_models=[ddpg_vrt,idm]"]
# the README's recipe, on the partition and account tools/slurm-cluster.sh makes
SLURM = ["launcher=slurm", "launcher_args=['hydra.launcher.partition=cpu','hydra.launcher.account=carfollow',"
         "'hydra.launcher.mem_gb=2','hydra.launcher.timeout_min=20']", "drivers_per_job=2"]
DRIVERS = 4
DDPG_JOB = Path("runs/synthetic/ddpg_vrt/driver-all-2x0/seed-0")  # drivers block 0, the one cancelled
DDPG_OTHER = Path("runs/synthetic/ddpg_vrt/driver-all-2x1/seed-0")


def slurm_down() -> str | None:
    """Why no job can be submitted here, or None."""
    for tool in ("sinfo", "sbatch", "sacct", "scancel"):
        if not shutil.which(tool):
            return f"no {tool} on PATH (start a cluster: tools/slurm-cluster.sh start)"
    try:  # sinfo retries for ~20 s when no slurmctld answers
        out = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True, timeout=8)
    except subprocess.TimeoutExpired:
        return "sinfo: no answer from slurmctld in 8 s (tools/slurm-cluster.sh start)"
    states = out.stdout.split()
    if out.returncode or not any(s.rstrip("*") in ("idle", "mix", "alloc", "comp") for s in states):
        return f"sinfo: no node up ({(out.stderr or ' '.join(states) or 'no nodes').strip()[:200]})"
    acct = subprocess.run(["sacct", "-n", "-X", "-S", "now-1minutes"], capture_output=True, text=True, timeout=20)
    if acct.returncode:  # submitit could not tell a cancelled job from a running one
        return f"sacct: accounting is off ({acct.stderr.strip()[:200]}); tools/slurm-cluster.sh starts it"
    return None


@pytest.fixture(scope="module")
def cluster():
    reason = slurm_down()
    if reason:
        pytest.skip(f"SLURM is not up: {reason}")


def test_slurm_job_id_names_the_job_as_sacct_does():
    assert slurm_job_id({}) is None
    assert slurm_job_id({"SLURM_JOB_ID": "18"}) == "18"
    assert slurm_job_id({"SLURM_JOB_ID": "23", "SLURM_ARRAY_JOB_ID": "19", "SLURM_ARRAY_TASK_ID": "3"}) == "19_3"


def command(out: Path) -> list[str]:
    return [sys.executable, "-m", "carfollow.reproduce", *PROFILE, *SLURM, f"hydra.run.dir={out}"]


def run_env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def numbers(results: dict) -> dict:
    """What the report states, without timings, versions or paths (at any depth: each seed's
    entry under ``per_seed`` names its checkpoints too)."""
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k != "checkpoints" and not k.startswith("fit_seconds")}
        return [strip(v) for v in x] if isinstance(x, list) else x

    return {"table1": results["table1"], "styles": results["styles"], "models": strip(results["models"])}


def sacct(job_ids) -> dict[str, str]:
    out = subprocess.run(["sacct", "-n", "-X", "-P", "-o", "JobID,State", "-j", ",".join(job_ids)],
                         capture_output=True, text=True, check=True, timeout=30).stdout
    return dict(line.split("|", 1) for line in out.splitlines() if line)


def job_log(out: Path, job_id: str) -> str:
    """submitit's log of a job: ``<sweep dir>/.submitit/<job id>/<job id>_0_log.out``."""
    return (out / "runs" / ".submitit" / job_id / f"{job_id}_0_log.out").read_text()


def submitted(out: Path) -> list[str]:
    """The sbatch submissions of a run (a job, or an array of tasks): submitit's folders
    ``runs/.submitit/<job id>`` (an array's tasks have folders ``<array id>_<task>`` beside it)."""
    folder = out / "runs" / ".submitit"
    return sorted((p.name for p in folder.iterdir() if p.name.isdigit()), key=int) if folder.exists() else []


def ddpg_block0_task(out: Path) -> str | None:
    """The array task of the DDPGvRT sweep that trains drivers block 0: task 0 of the array whose
    task logs are DDPGvRT's (the sweep's jobs are the blocks in order)."""
    folder = out / "runs" / ".submitit"
    for array in submitted(out):
        log = folder / f"{array}_0" / f"{array}_0_0_log.out"
        if log.exists() and "ddpg_vrt" in log.read_text():
            return f"{array}_0"
    return None


def wait_released(job: Path, timeout: float = 120.0) -> None:
    """Wait until no process holds the job folder's lock (train.py's ``exclusive(<folder>/job)``):
    sacct says CANCELLED, and with it the sweep fails, before slurmd has reaped the killed job's
    processes (seen in CI: the rerun was refused because the cancelled job still held its folder),
    so the rerun waits for the job to be gone, as a user would."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with exclusive(job):
                return
        except JobRefused as e:
            assert time.monotonic() < deadline, f"{e} ({timeout} s after scancel)"
            time.sleep(0.5)


@pytest.fixture(scope="module")
def local_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="reproduce", overrides=[*PROFILE, "launcher=local", f"paths.root={out}"])
    reproduce(cfg, out)
    return json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def slurm_run(cluster, tmp_path_factory) -> dict:
    """The reproduce command on SLURM, its DDPGvRT job cancelled mid-run, then the same command again."""
    root = tmp_path_factory.mktemp("slurm")
    out = root / "report"
    state, metrics = out / DDPG_JOB / "train_state" / "batch-0.pt", out / DDPG_JOB / "metrics.json"
    with open(root / "first.log", "w") as log:
        first = subprocess.Popen(command(out), cwd=root, env=run_env(), stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 600
            while not state.exists() and first.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
            assert state.exists(), f"no saved episode within 600 s: {(root / 'first.log').read_text()[-3000:]}"
            cancelled = ddpg_block0_task(out)
            assert cancelled, f"no DDPGvRT array task among {submitted(out)}"
            # frozen first (SIGSTOP), so that it cannot finish between this check and the kill
            subprocess.run(["scontrol", "suspend", cancelled], check=True, timeout=30)
            assert not metrics.exists(), "the DDPGvRT job finished before it could be cancelled"
            # SIGKILL at once: plain scancel sends SIGTERM, which submitit's job ignores for SLURM's
            # KillWait (30 s), time enough for a tiny job to finish (seen in CI)
            subprocess.run(["scancel", "--signal=KILL", "--full", cancelled], check=True, timeout=30)
            first_rc = first.wait(timeout=300)  # submitit reads CANCELLED from sacct: the sweep fails
        finally:
            if first.poll() is None:
                first.kill()
            if submitted(out):  # no job of a failed run left running
                subprocess.run(["scancel", *submitted(out)], timeout=30)
    first_log = (root / "first.log").read_text()
    wait_released(out / DDPG_JOB / "job")
    again = subprocess.run(command(out), cwd=root, env=run_env(), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    return {"out": out, "cancelled": cancelled, "first_rc": first_rc, "first_log": first_log,
            "log": again.stdout + again.stderr}


@pytest.mark.slurm  # every test with it needs the fixture cluster (through slurm_run)
def test_every_calibration_job_ran_as_a_slurm_job(slurm_run):
    out = slurm_run["out"]
    metrics = {p.parent.relative_to(out): json.loads(p.read_text()) for p in (out / "runs").rglob("metrics.json")}
    assert len(metrics) == 2 + DRIVERS, sorted(metrics)  # two DDPGvRT blocks, an IDM job per driver
    ids = {folder: m["slurm_job_id"] for folder, m in metrics.items()}
    assert all(ids.values()) and len(set(ids.values())) == len(ids), ids
    # the first command submitted both sweeps at once: DDPGvRT as an array of its two driver blocks,
    # the IDM as an array with a task per driver; the rerun only the cancelled block (a single job:
    # submitit submits no array of one)
    ddpg_array = slurm_run["cancelled"].split("_")[0]
    assert ids[DDPG_OTHER] == f"{ddpg_array}_1" and "_" not in ids[DDPG_JOB], ids
    idm = [i.split("_") for f, i in ids.items() if f.parts[2] == "idm"]
    assert len({a for a, _ in idm}) == 1 and sorted(t for _, t in idm) == [str(t) for t in range(DRIVERS)], ids
    assert submitted(out) == sorted([ddpg_array, idm[0][0], ids[DDPG_JOB]], key=int)
    # both sweeps went out with the first command, although its DDPGvRT sweep failed: one after the
    # other, the IDM's would have waited for the rerun, after the rerun's DDPGvRT job
    assert max(int(ddpg_array), int(idm[0][0])) < int(ids[DDPG_JOB])
    states = sacct(ids.values())
    assert states == {i: "COMPLETED" for i in ids.values()}, states
    for folder, job_id in ids.items():  # each job's submitit log is that job's training log
        log = job_log(out, job_id)
        assert f"job_id={job_id}," in log and "Job completed successfully" in log, (folder, log[-2000:])
        assert metrics[folder]["model"] in log
    for log in (slurm_run["first_log"], slurm_run["log"]):
        assert "Bypassing sacct error" not in log  # submitit's polls were answered


@pytest.mark.slurm
def test_report_numbers_equal_the_local_launchers(slurm_run, local_results):
    results = json.loads((slurm_run["out"] / "results.json").read_text())
    assert results["config"]["launcher"] == "slurm" and local_results["config"]["launcher"] == "local"
    assert set(results["models"]) == {"ddpg_vrt", "idm"}
    # the split run's numbers are the unsplit run's: every score exactly, the errors the DDPG trainer
    # records per episode for its selection rules to float rounding (float32 rollouts padded to the
    # longest period of the batch, which the split changes)
    got, want = flat(numbers(results)), flat(numbers(local_results))
    assert got.keys() == want.keys()
    exact = {k for k, v in want.items() if "/selection/" not in k or not isinstance(v, float)}
    assert {k: got[k] for k in exact} == {k: want[k] for k in exact}
    assert {k: got[k] for k in want.keys() - exact} == pytest.approx({k: want[k] for k in want.keys() - exact}, rel=1e-6)
    assert (slurm_run["out"] / "REPORT.md").exists()


@pytest.mark.slurm
def test_a_cancelled_job_resumes_when_the_command_is_rerun(slurm_run):
    """The cancelled DDPGvRT job failed the first command; the rerun resumed it from its saved
    episode (the report's numbers equal the local launcher's: the test above)."""
    out, cancelled = slurm_run["out"], slurm_run["cancelled"]
    assert slurm_run["first_rc"] != 0
    assert sacct([cancelled])[cancelled].startswith("CANCELLED")
    m = json.loads((out / DDPG_JOB / "metrics.json").read_text())
    # (not m["invocations"]: FitClock saves every 30 s, and a job killed sooner leaves no count)
    assert m["slurm_job_id"] != cancelled
    assert "resuming after episode 1 of 4" in job_log(out, m["slurm_job_id"])
    assert "resuming" not in job_log(out, cancelled)
