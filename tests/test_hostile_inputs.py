"""Reliability, second round (docs/reliability.md, "Hostile inputs"): driver ids that never merge or
collide, checkpoints that belong to their job, no code from data files, clean one-line errors."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from carfollow.config import custom_data_name
from carfollow.data import Dataset, Period, load_dataset
from carfollow.data.validate import DataError
from carfollow.errors import ConfigError, JobRefused
from carfollow.models.checkpoint import CheckpointError, load_checkpoint
from carfollow.models.registry import safe_name
from carfollow.train import resolve_drivers, run

from .helpers import alive, compose_custom, compose_train, periods_of, write_csv

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": ""}


def job_dir(tmp_path, data: Path, model: str, driver="all", seed=0) -> Path:
    return tmp_path / "runs" / custom_data_name(str(data)) / model / f"driver-{driver}" / f"seed-{seed}"


# --- 1. CSV ids are text ------------------------------------------------------------------------------
@pytest.mark.parametrize("ids", [("3", "03"), ("1e3", "1000"), ("007", "7.0"), ("NA", "null")])
def test_csv_ids_that_look_alike_as_numbers_stay_apart(tmp_path, ids):
    ds = load_dataset(write_csv(tmp_path / "ids.csv", periods_of(ids)))
    assert ds.drivers == list(ids)
    assert resolve_drivers(ds, ids[1]) == [ids[1]]


def test_loess_on_ids_3_and_03_trains_two_drivers_with_two_checkpoints(tmp_path):
    data = write_csv(tmp_path / "ids.csv", periods_of(["3", "03"], gaps=[12.0, 25.0]))
    out = tmp_path / "job"
    result = run(compose_custom(data, tmp_path / "runs", "model=loess"), out)
    assert set(result["drivers"]) == {"3", "03"}
    files = sorted(p.name for p in (out / "models").glob("*.pt"))
    assert files == ["03.pt", "3.pt"]
    assert run(compose_custom(data, tmp_path / "runs", "model=loess", "driver=03"), tmp_path / "one")["drivers"].keys() == {"03"}


# --- 2. file names from ids are one to one ------------------------------------------------------------
def test_ids_x_slash_1_and_x_1_get_their_own_checkpoints_and_scores(tmp_path):
    assert safe_name("x_1") == "x_1" and safe_name("x/1") != "x_1" and safe_name("x/1").startswith("x_1-")
    assert len({safe_name(d) for d in ("x/1", "x_1", "x:1", "x 1", "..", ".x", "")}) == 7
    # driver x/1 keeps a 12 m gap, x_1 a 25 m gap: each must be scored with its own model
    data = write_csv(tmp_path / "ids.csv", periods_of(["x/1", "x_1"], gaps=[12.0, 25.0]))
    out = tmp_path / "job"
    result = run(compose_custom(data, tmp_path / "runs", "model=loess"), out)
    paths = result["checkpoints"]
    assert paths["x/1"] != paths["x_1"] and all(Path(p).exists() for p in paths.values())
    assert {load_checkpoint(p)["owner"]["driver"] for p in paths.values()} == {"x/1", "x_1"}
    for d in ("x/1", "x_1"):
        assert result["drivers"][d]["validation"]["spacing_rmspe"] < 0.05


def test_ids_that_clash_on_a_case_insensitive_disk_are_an_error(tmp_path):
    data = write_csv(tmp_path / "ids.csv", periods_of(["A", "a"]))
    with pytest.raises(DataError, match=r"driver ids 'A' and 'a' would share the checkpoint file"):
        run(compose_custom(data, tmp_path / "runs", "model=zero"), tmp_path / "job")


# --- 3. a job reuses only its own checkpoints ------------------------------------------------------------
def test_a_checkpoint_of_another_model_in_a_jobs_folder_is_refused_naming_both(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    zero = run(compose_custom(data, tmp_path / "runs", "model=zero"), tmp_path / "zero")
    loess_dir = tmp_path / "loess"
    (loess_dir / "models").mkdir(parents=True)
    shutil.copy(zero["checkpoints"]["a"], loess_dir / "models" / "a.pt")
    with pytest.raises(CheckpointError, match=r"a\.pt: this checkpoint is zero model 'zero' \(driver 'a'.*"
                                              r"not this job's loess model 'loess' \(driver 'a'"):
        run(compose_custom(data, tmp_path / "runs", "model=loess"), loess_dir)
    # nor one of the same model written by another job (other settings: another fingerprint)
    other = run(compose_custom(data, tmp_path / "runs", "model=loess", "model.span=0.5"), tmp_path / "other")
    shutil.copy(other["checkpoints"]["a"], loess_dir / "models" / "a.pt")
    with pytest.raises(CheckpointError, match=r"this checkpoint is loess model 'loess' .*job [0-9a-f]{12}\), not this"):
        run(compose_custom(data, tmp_path / "runs", "model=loess"), loess_dir)
    assert (loess_dir / "models" / "a.pt").read_bytes() == Path(other["checkpoints"]["a"]).read_bytes()  # untouched


def test_a_checkpoint_that_records_no_owner_is_refused(tmp_path):
    from carfollow.models.checkpoint import save_checkpoint

    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    save_checkpoint(tmp_path / "job" / "models" / "a.pt", "zero", {})
    with pytest.raises(CheckpointError, match="records no owning job"):
        run(compose_custom(data, tmp_path / "runs", "model=zero"), tmp_path / "job")


def test_a_resumed_job_reuses_its_own_checkpoints(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    out = tmp_path / "job"
    first = run(compose_custom(data, tmp_path / "runs", "model=loess"), out)
    (out / "metrics.json").unlink()  # interrupted after fitting: the checkpoints are this job's
    stamp = (out / "models" / "a.pt").stat().st_mtime_ns
    assert run(compose_custom(data, tmp_path / "runs", "model=loess"), out)["drivers"] == first["drivers"]
    assert (out / "models" / "a.pt").stat().st_mtime_ns == stamp


# --- 4. kill -9 of a local multirun ends its workers ---------------------------------------------------------
@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_a_local_multirun_ends_its_workers(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    root = tmp_path / "runs"
    cmd = [sys.executable, "-m", "carfollow.train", "-m", "model=idm", "driver=a,b", "data=custom", f"data.path={data}",
           f"paths.root={root}", "progress=false", "hydra/launcher=local", "hydra.launcher.n_jobs=2",
           "model.population=400", "model.max_generations=100000", "model.stall_generations=100000", "model.runs=1"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    locks = [job_dir(tmp_path, data, "idm", d) / "job.lock" for d in ("a", "b")]
    deadline = time.time() + 120
    while not all(p.exists() and p.read_text().strip() for p in locks) and time.time() < deadline:
        time.sleep(0.2)
    workers = [int(p.read_text()) for p in locks]
    assert all(alive(w) for w in workers) and proc.pid not in workers
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    while any(alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(alive(w) for w in workers), "the multirun's workers outlived their killed parent"


# --- 5. physically impossible values ---------------------------------------------------------------------
@pytest.mark.parametrize("column,value,what", [("spacing", 1e30, "spacing 1e\\+30 m > 1000 m"),
                                               ("v_follower", 150.0, "speed 150 m/s outside"),
                                               ("a_follower", 80.0, "acceleration 80 m/s\\^2 beyond")])
def test_impossible_values_are_errors_naming_file_column_and_row(tmp_path, column, value, what):
    frame = Dataset(periods_of(["a", "b"])).to_frame()
    frame["a_follower"] = 0.0
    frame.loc[7, column] = value
    path = tmp_path / "bad.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match=rf"{path}, column '{column}', row 9: {what}"):
        load_dataset(path)


# --- 6. reproduce refuses a taken folder before writing anything ---------------------------------------------
def test_reproduce_into_another_runs_folder_writes_nothing(tmp_path):
    out = tmp_path / "theirs"
    (out / "stages").mkdir(parents=True)
    (out / "REPORT.md").write_text("their report")
    (out / "stages" / "run.json").write_text(json.dumps({"settings": {"name": "theirs"}, "data": "x", "code": ""}))
    before = sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
    proc = subprocess.run([sys.executable, "-m", "carfollow.reproduce", "experiment=tiny", f"paths.root={out}"],
                          cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "holds the report of another run" in proc.stderr and "Traceback" not in proc.stderr
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == before
    assert not (tmp_path / "outputs").exists()


# --- 7. a kind that does not match its schema --------------------------------------------------------------
def test_a_kind_that_does_not_match_its_schema_is_a_config_error(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    with pytest.raises(ConfigError, match=r"model\.kind='idm', but model=loess holds the settings of kind 'loess'"):
        run(compose_custom(data, tmp_path / "runs", "model=loess", "model.kind=idm"), tmp_path / "job")
    assert not (tmp_path / "job" / "fingerprint.json").exists()


# --- 8. pickles: see tests/test_event_files.py; the presets --------------------------------------------------
def test_pickles_are_an_opt_in_only_for_the_shared_transfollower_files(tmp_path):
    assert compose_train(["data=custom", "data.path=x.npy", "model=zero"]).data.allow_pickle is False
    assert compose_train(["data=synthetic", "model=zero"]).data.allow_pickle is False
    assert compose_train(["data=ngsim_transfollower", "model=zero"]).data.allow_pickle is True


# --- the surprising ones ----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_of_an_idm_job_says_one_line(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    cmd = [sys.executable, "-m", "carfollow.train", "model=idm", "driver=a", "data=custom", f"data.path={data}",
           f"paths.root={tmp_path / 'runs'}", "progress=false", "model.population=400",
           "model.max_generations=100000", "model.stall_generations=100000", "model.runs=1"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    started = job_dir(tmp_path, data, "idm", "a") / "fit_time.json"
    deadline = time.time() + 120
    while not started.exists() and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM
    assert "stopped by SIGTERM; resume with the same command" in err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err


def test_a_driver_without_validation_periods_is_warned_about(tmp_path, caplog):
    periods = [p for p in periods_of(["a", "b"]) if not (p.driver == "b" and p.split == "validation")]
    data = write_csv(tmp_path / "d.csv", periods)
    with caplog.at_level("WARNING", logger="carfollow.train"):
        result = run(compose_custom(data, tmp_path / "runs", "model=zero"), tmp_path / "job")
    assert result["drivers"]["b"]["validation"] == {}
    assert "driver 'b' has no validation periods" in caplog.text


def test_after_a_data_error_the_fixed_file_runs_without_force(tmp_path):
    path = tmp_path / "d.csv"
    frame = Dataset(periods_of(["a", "b"])).to_frame()
    bad = frame.copy()
    bad.loc[3, "spacing"] = -1.0
    bad.to_csv(path, index=False)
    with pytest.raises(DataError, match="spacing -1 m <= 0"):
        run(compose_custom(path, tmp_path / "runs", "model=zero"), tmp_path / "job")
    frame.to_csv(path, index=False)
    assert set(run(compose_custom(path, tmp_path / "runs", "model=zero"), tmp_path / "job")["drivers"]) == {"a", "b"}


def test_an_interrupted_job_that_saved_models_is_still_protected(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    out = tmp_path / "job"
    run(compose_custom(data, tmp_path / "runs", "model=zero"), out)
    (out / "metrics.json").unlink()
    with pytest.raises(JobRefused, match=r"started \(and interrupted\) with other inputs"):
        run(compose_custom(data, tmp_path / "runs", "model=zero", "seed=3"), out)


def test_a_metrics_file_edited_by_hand_is_refused_or_redone(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    out = tmp_path / "job"
    first = run(compose_custom(data, tmp_path / "runs", "model=zero"), out)
    metrics = json.loads((out / "metrics.json").read_text())
    metrics["drivers"]["a"]["validation"]["spacing_rmspe"] = 0.0001
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    with pytest.raises(JobRefused, match=r"metrics\.json was changed since its job wrote it"):
        run(compose_custom(data, tmp_path / "runs", "model=zero"), out)
    redone = run(OmegaConf.merge(compose_custom(data, tmp_path / "runs", "model=zero"), {"redo_changed": True}), out)
    assert redone["drivers"] == first["drivers"]
    assert run(compose_custom(data, tmp_path / "runs", "model=zero"), out)["drivers"] == first["drivers"]  # reusable again


def test_negative_driver_index_and_zero_threads_are_rejected(tmp_path):
    data = write_csv(tmp_path / "d.csv", periods_of(["a", "b"]))
    with pytest.raises(KeyError, match="there are no negative ones"):
        run(compose_custom(data, tmp_path / "runs", "model=zero", "driver=-1"), tmp_path / "job")
    with pytest.raises(ConfigError, match="threads=0: a job needs at least 1"):
        run(compose_custom(data, tmp_path / "runs", "model=zero", "threads=0"), tmp_path / "job2")


def test_inf_is_named_as_inf(tmp_path):
    frame = Dataset(periods_of(["a"])).to_frame()
    frame.loc[4, "v_leader"] = np.inf
    path = tmp_path / "inf.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"column 'v_leader', row 6: 1 non-numeric, NaN or infinite value\(s\) "
                                        r"\(first: inf\)$"):
        load_dataset(path)


def test_a_user_error_prints_one_line_without_a_traceback(tmp_path):
    path = tmp_path / "d.csv"
    Dataset(periods_of(["a"])).to_frame().drop(columns=["spacing"]).to_csv(path, index=False)
    cmd = [sys.executable, "-m", "carfollow.train", "model=zero", "data=custom", f"data.path={path}",
           f"paths.root={tmp_path / 'runs'}", "progress=false"]
    quiet = subprocess.run(cmd, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120)
    assert quiet.returncode == 1
    assert f"error: {path}: missing column(s) ['spacing']" in quiet.stderr
    assert "Traceback" not in quiet.stderr and "Error executing job" not in quiet.stderr
    full = subprocess.run(cmd, cwd=tmp_path, env={**ENV, "HYDRA_FULL_ERROR": "1"}, capture_output=True, text=True,
                          timeout=120)
    assert full.returncode == 1 and "Traceback" in full.stderr and "DataError" in full.stderr


def test_pandas_keeps_key_cells_blank_only_when_empty(tmp_path):
    frame = Dataset(periods_of(["a", "b"])).to_frame()
    frame["driver"] = frame["driver"].astype(object)
    frame.loc[2, "driver"] = ""
    path = tmp_path / "blank.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"column 'driver', row 4: blank driver"):
        load_dataset(path)
    assert pd.read_csv(path, nrows=0).columns.tolist()[0] == "driver"


def test_loess_on_degenerate_data_is_a_data_error_naming_the_driver(tmp_path):
    """A constant gap and no relative speed: scikit-misc's bare "Extrapolation not allowed with
    blending" becomes an error naming the file, the driver and the flat predictors."""
    rng = np.random.default_rng(0)
    periods = []
    for i in range(4):
        vl = np.clip(10 + np.cumsum(rng.normal(0, 0.05, 60)), 0, None)
        periods.append(Period("a", f"p{i}", "calibration" if i < 3 else "validation", vl, vl.copy(), np.full(60, 15.0)))
    data = write_csv(tmp_path / "flat.csv", periods)
    with pytest.raises(DataError, match=r"flat\.csv: loess cannot fit driver 'a' \(\d+ samples; range of rel_speed 0, "
                                        r"spacing 0, speed .*\): Extrapolation not allowed with blending\. Its calibration"):
        run(compose_custom(data, tmp_path / "runs", "model=loess"), tmp_path / "job")
