"""The code part of a job's fingerprint is the import closure of what the job runs, not the package."""

import json
import shutil
from pathlib import Path

import pytest

from carfollow import fingerprint
from carfollow.train import job_fingerprint, job_modules

from .helpers import compose_train

PACKAGE = Path(fingerprint.__file__).resolve().parent


def write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_closure_follows_every_import_form_and_only_those(tmp_path):
    root = tmp_path / "carfollow"
    write(root, "__init__.py", "")
    write(root, "job.py", "import os\nfrom .a import x\nfrom . import b\nimport carfollow.c\n"
                          "def f():\n    from .pkg.deep import y\n")
    write(root, "a.py", "x = 1\n")
    write(root, "b.py", "from .a import x\n")
    write(root, "c.py", "")
    write(root, "pkg/__init__.py", "from .side import z\n")  # runs before pkg.deep: in the closure
    write(root, "pkg/side.py", "from ..a import x\nz = 0\n")
    write(root, "pkg/deep.py", "from .. import a\ny = 2\n")
    write(root, "unused.py", "from . import a\n")
    write(root, "dynamic.py", "")
    write(root, "loader.py", "import importlib\nimportlib.import_module('carfollow.' + 'dynamic')\n")
    assert fingerprint.closure(["carfollow.job"], root) == [
        "carfollow", "carfollow.a", "carfollow.b", "carfollow.c", "carfollow.job", "carfollow.pkg",
        "carfollow.pkg.deep", "carfollow.pkg.side"]
    assert fingerprint.closure(["carfollow.loader"], root) == ["carfollow", "carfollow.loader"]
    with pytest.raises(ModuleNotFoundError, match="carfollow.nothere"):
        fingerprint.closure(["carfollow.nothere"], root)


def test_a_ddpg_job_runs_the_simulator_and_data_layers_but_not_traffic_sumo_or_other_kinds():
    modules = fingerprint.closure(job_modules("ddpg"))
    for needed in ("carfollow.train", "carfollow.models.ddpg.trainer", "carfollow.sim.simulator",
                   "carfollow.sim.scoring", "carfollow.data.dataset", "carfollow.data.adapters"):
        assert needed in modules
    for foreign in ("carfollow.traffic", "carfollow.sumo", "carfollow.report", "carfollow.models.idm",
                    "carfollow.models.rnn", "carfollow.sim.chain", "carfollow.reproduce"):
        assert not any(m == foreign or m.startswith(foreign + ".") for m in modules), foreign


@pytest.fixture
def ddpg_job(tmp_path, tiny_data):
    """A copy of the package (edited by the tests, file by file) and a DDPGvRT job's config."""
    copy = tmp_path / "carfollow"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    data = tiny_data
    cfg = compose_train(["model=ddpg_vrt", "data=custom", f"data.path={data}", f"paths.root={tmp_path}/runs"])
    return copy, cfg


def append(path: Path, text: str) -> None:
    with open(path, "a") as f:
        f.write(f"\n# {text}\n")


def test_edits_of_traffic_sumo_report_or_another_kind_do_not_refit_a_ddpg_job(ddpg_job):
    copy, cfg = ddpg_job
    first = job_fingerprint(cfg, package=copy)
    assert first["code"]["of"] == "ddpg"
    assert len(first["code"]["modules"]) == len(fingerprint.closure(job_modules("ddpg"))) > 10
    for rel in ("traffic/ring.py", "traffic/__init__.py", "sumo/control.py", "sumo/__init__.py", "report/figures.py",
                "models/idm.py", "models/rnn.py", "sim/chain.py", "reproduce.py"):
        append(copy / rel, "an edit that cannot change a DDPG fit")
    assert job_fingerprint(cfg, package=copy) == first


def test_an_edit_of_the_simulator_refits_a_ddpg_job_naming_the_file(ddpg_job):
    copy, cfg = ddpg_job
    first = job_fingerprint(cfg, package=copy)
    assert "carfollow/sim/simulator.py" in first["code"]["modules"]
    append(copy / "sim" / "simulator.py", "an edit of the simulator")
    edited = job_fingerprint(cfg, package=copy)
    assert edited["code"]["version"] != first["code"]["version"]
    (line,) = fingerprint.changes(first, edited)
    assert line.startswith("code of ddpg: ") and line.endswith("; carfollow/sim/simulator.py changed")  # that file only


def test_a_fingerprint_of_the_whole_package_code_is_refused_naming_the_code(tmp_path, tiny_data):
    """A job recorded by an older version (its code: one string over the whole package) is not
    reused: it is refused like any other change, the message naming the code."""
    data = tiny_data
    cfg = compose_train(["model=zero", "data=custom", f"data.path={data}", f"paths.root={tmp_path}/runs"])
    fresh = job_fingerprint(cfg)
    old = {**fresh, "code": "0.1.0+0123456789ab"}
    folder = tmp_path / "job"
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps({"fingerprint": old}))
    with pytest.raises(RuntimeError, match=r"(?s)what changed:\n  code of zero: 0\.1\.0\+0123456789ab \(the whole "
                                           r"package.*\) -> 0\.1\.0\+[0-9a-f]{12} \(\d+ modules\).*force=true"):
        fingerprint.changed_job(folder, fresh)
    assert fingerprint.changed_job(folder, fresh, redo=True)
    (folder / "metrics.json").write_text(json.dumps({"fingerprint": fresh}))
    assert not fingerprint.changed_job(folder, fresh)
