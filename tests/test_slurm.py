"""The calibration sweeps on a real SLURM scheduler: `python -m carfollow.reproduce launcher=slurm`.

Needs a cluster (`tools/slurm-cluster.sh start`, as .ci/run does; `make slurm-up`); every test here
skips, saying why, when `sinfo` finds none. The profile is the tiny one cut to two models (DDPGvRT, all
drivers in one job, and the IDM, one job per driver: both kinds of sweep) without the adaptivity
stage, which runs in the pipeline's own process: five SLURM jobs, two sbatch calls.

One SLURM run serves every test (the machine has two cores): its DDPGvRT job is cancelled with
`scancel` once its first episode is saved, which fails the command, and the same command is run
again. The uncancelled run it is held against is the local launcher's, for the same seed.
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

from carfollow.reproduce import run as reproduce
from carfollow.train import CONF_DIR, slurm_job_id

PROFILE = ["experiment=tiny", "seeds=[0]", "models=[ddpg_vrt,idm]", "adaptivity.n_drivers=0", "overrides.ddpg.episodes=4",
           "figure6_model=ddpg_vrt", "figure8_models=[ddpg_vrt,idm]"]
# the README's recipe, on the partition and account tools/slurm-cluster.sh makes
SLURM = ["launcher=slurm", "launcher_args=['hydra.launcher.partition=cpu','hydra.launcher.account=carfollow',"
         "'hydra.launcher.mem_gb=2','hydra.launcher.timeout_min=20']"]
DRIVERS = 4
DDPG_JOB = Path("runs/synthetic/ddpg_vrt/driver-all/seed-0")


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
    """The SLURM jobs a run submitted: submitit's folders ``runs/.submitit/<job id>``."""
    folder = out / "runs" / ".submitit"
    return sorted((p.name for p in folder.iterdir() if p.name.isdigit()), key=int) if folder.exists() else []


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
            (cancelled,) = submitted(out)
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
    again = subprocess.run(command(out), cwd=root, env=run_env(), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    return {"out": out, "cancelled": cancelled, "first_rc": first_rc, "first_log": first_log,
            "log": again.stdout + again.stderr}


@pytest.mark.slurm  # every test with it needs the fixture cluster (through slurm_run)
def test_every_calibration_job_ran_as_a_slurm_job(slurm_run):
    out = slurm_run["out"]
    metrics = {p.parent.relative_to(out): json.loads(p.read_text()) for p in (out / "runs").rglob("metrics.json")}
    assert len(metrics) == 1 + DRIVERS, sorted(metrics)
    ids = {folder: m["slurm_job_id"] for folder, m in metrics.items()}
    assert all(ids.values()) and len(set(ids.values())) == len(ids), ids
    # one sbatch per sweep: DDPGvRT (a single job: submitit submits no array of one), then the
    # IDM as an array with a task per driver
    idm = [i.split("_") for f, i in ids.items() if f.parts[2] == "idm"]
    assert "_" not in ids[DDPG_JOB] and len({a for a, _ in idm}) == 1, ids
    assert sorted(t for _, t in idm) == [str(t) for t in range(DRIVERS)], ids
    assert submitted(out) == [slurm_run["cancelled"], ids[DDPG_JOB], idm[0][0]]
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
    assert numbers(results) == numbers(local_results)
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
