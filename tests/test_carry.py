"""tools/carry-run.sh: what a packed run keeps and leaves out, and unpacking it into any empty folder."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "carry-run.sh"
pytestmark = pytest.mark.skipif(not all(shutil.which(t) for t in ("xz", "tar", "split", "realpath")),
                                reason="needs xz, tar, split and realpath")


def _run(*args, check=True, **env):
    return subprocess.run(["bash", str(TOOL), *map(str, args)], capture_output=True, text=True, check=check,
                          env={**os.environ, "PYTHON": sys.executable, **env})


#: numpy's AVX2 kernels: drivers written so are the bytes any x86 machine can write again
AVX2 = {"NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL"}


def _drivers(out: Path, seed: int = 1) -> Path:
    subprocess.run([sys.executable, "-m", "data_synth", "--out", str(out), "--drivers", "2", "--periods", "4",
                    "--calibration", "3", "--trip-seconds", "300", "--seed", str(seed), "--quiet"],
                   check=True, env={**os.environ, **AVX2}, cwd=TOOL.parents[1])
    return out


def _job(root: Path, model: str, finished: bool) -> Path:
    job = root / "runs" / "synthetic" / model / "driver-all" / "seed-0"
    (job / "models").mkdir(parents=True)
    (job / "models" / "d0.pt").write_bytes(b"policy")
    (job / "train_state").mkdir()
    (job / "train_state" / "batch-0.pt").write_bytes(b"state" * 100)
    (job / "train_state" / "batch-0.pt.lock").write_text("123")
    (job / "job.lock").write_text("123")
    if finished:
        (job / "metrics.json").write_text("{}")
    return job


def test_pack_keeps_what_resumes_and_unpacks_into_any_empty_folder(tmp_path):
    run = tmp_path / "report"
    done, adapt, busy = _job(run, "ddpg_s", True), _job(run, "ddpg_vrt", True), _job(run, "ddpg_srt", False)
    synth = _drivers(run / "data" / "synthetic-d2-p4-s1")  # generated: unpack writes it again
    generated = {f.name: f.read_bytes() for f in synth.iterdir()}
    user = run / "data" / "my-drivers"  # not the generator's: packed as it is
    user.mkdir()
    (user / "dataset.parquet").write_bytes(b"rows")
    platoons = run / "data" / "platoons"  # the generator's platoon runs: packed as they are too
    platoons.mkdir()
    (platoons / "config.json").write_text('{"generator": {"aggressive_fraction": 0.5}, "platoons": {"runs": 2}}')
    (platoons / "dataset.parquet").write_bytes(b"platoon rows")
    (run / "stages").mkdir()
    (run / "stages" / "run.json").write_text("{}")
    (run / "stages" / "run.lock").write_text("1")
    state = os.urandom(20_000)  # a trainer state does not compress: it is split into parts
    (busy / "train_state" / "batch-0.pt").write_bytes(state)
    out = tmp_path / "carry" / "run"
    _run("pack", run, out, PART_SIZE="4k")
    parts = list(out.parent.glob("run.tar.xz.part-*"))
    assert len(parts) >= 5 and max(p.stat().st_size for p in parts) <= 4096
    assert "exist" in _run("pack", run, out, check=False).stderr  # parts are never overwritten

    shutil.rmtree(run)
    run = tmp_path / "elsewhere"  # any empty folder: the pipeline finds the checkpoints where it is now
    done, adapt, busy = (run / j.relative_to(tmp_path / "report") for j in (done, adapt, busy))
    _run("unpack", out, run)
    rel = {p.relative_to(run).as_posix() for p in run.rglob("*") if p.is_file()}
    job = lambda j: j.relative_to(run).as_posix()  # noqa: E731
    assert f"{job(done)}/models/d0.pt" in rel and f"{job(done)}/metrics.json" in rel
    assert f"{job(done)}/train_state/batch-0.pt" not in rel  # finished: never read again
    assert f"{job(adapt)}/train_state/batch-0.pt" not in rel  # its policies hold the critics adaptivity needs
    assert f"{job(busy)}/train_state/batch-0.pt" in rel  # unfinished: resumes from it
    assert (busy / "train_state" / "batch-0.pt").read_bytes() == state
    assert not [p for p in rel if p.endswith(".lock")]
    assert "stages/run.json" in rel
    assert (run / "data" / "my-drivers" / "dataset.parquet").read_bytes() == b"rows"
    assert (run / "data" / "platoons" / "dataset.parquet").read_bytes() == b"platoon rows"
    # written again from their seed, byte for byte, with numpy's default kernels or else its AVX2 ones
    assert {f.name: f.read_bytes() for f in (run / synth.relative_to(tmp_path / "report")).iterdir()} == generated
    assert "carry-data.sha1" not in rel
    assert "not empty" in _run("unpack", out, run, check=False).stderr  # nothing is overwritten


def test_drivers_that_come_out_otherwise_are_refused_and_nothing_is_unpacked(tmp_path):
    """The jobs of a carried run hold the drivers' hash: drivers that this machine writes otherwise
    would refit every job, so unpack refuses instead of handing over a run that starts again."""
    run = tmp_path / "report"
    synth = _drivers(run / "data" / "synthetic-d2-p4-s1")
    (synth / "dataset.parquet").write_bytes((synth / "dataset.parquet").read_bytes() + b"\0")  # not the seed's
    _job(run, "ddpg_s", False)
    out = tmp_path / "carry" / "run"
    _run("pack", run, out)
    target = tmp_path / "new"
    target.mkdir()
    done = _run("unpack", out, target, check=False)
    assert done.returncode == 3 and "synthetic-d2-p4-s1: the drivers this machine writes" in done.stderr
    assert not any(target.iterdir()) and sorted(p.name for p in tmp_path.iterdir()) == ["carry", "new", "report"]  # no staging folder left
    done = _run("unpack", out, tmp_path / "new2", check=False, PYTHON="/nonexistent/python")
    assert done.returncode == 2 and "make setup" in done.stderr and not (tmp_path / "new2").exists()


def test_a_refusal_names_the_libraries_that_wrote_the_packed_drivers(tmp_path):
    """The parquet bytes name the pandas and pyarrow that wrote them, so another pyarrow writes other
    bytes from the same seed (27.0.0 against 26.0.1): the refusal says what to install."""
    pq = pytest.importorskip("pyarrow.parquet")
    run = tmp_path / "report"
    synth = _drivers(run / "data" / "synthetic-d2-p4-s1")
    table = pq.read_table(synth / "dataset.parquet")
    meta = json.loads(table.schema.metadata[b"pandas"])
    meta["creator"]["version"] = "0.0.1"  # as an older pyarrow would have written them
    pq.write_table(table.replace_schema_metadata({**table.schema.metadata, b"pandas": json.dumps(meta)}),
                   synth / "dataset.parquet")
    _job(run, "ddpg_s", False)
    out = tmp_path / "carry" / "run"
    _run("pack", run, out)
    done = _run("unpack", out, tmp_path / "new", check=False)
    assert done.returncode == 3 and "written with pyarrow==0.0.1, which this Python lacks" in done.stderr
    assert "pip install pyarrow==0.0.1" in done.stderr and "pandas==" not in done.stderr  # this one's pandas wrote them
    assert not (tmp_path / "new").exists()
