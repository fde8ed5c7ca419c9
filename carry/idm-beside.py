"""Start the learners run's IDM calibration sweep now, in the core DDPGv-H30 leaves idle.

On one machine `carfollow.reproduce` runs its sweeps one after the other, so once DDPGv-H30 is the
last job of the first sweep one of the two cores idles for hours while IDM's 36 GA jobs wait for
the second. This builds the very sweep command `make reproduce-learners` would launch next
(calibrate_stage's own code, with the launch replaced by a print) and starts it with one job at a
time. The jobs it finishes match the fingerprints the reproduce run computes, so that run reuses
them when it gets there ("all 36 job(s) finished before with these inputs"). Run from the run's
checkout (commit 94f9072), with the AVX2 variables of carry/README.md exported:

    .venv/bin/python /path/to/main/carry/idm-beside.py reports/learners >> idm.log 2>&1

It prints the process group id; `kill -TERM -- -<pgid>` stops it (the job in progress is redone).
`--dry-run` prints the command and starts nothing.
Start it only while the reproduce run is in its first sweep: two processes on one job refuse.
"""

import os
import subprocess
import sys
from pathlib import Path

from omegaconf import OmegaConf

from carfollow import reproduce as R
from carfollow.pipeline import sweep

args = [a for a in sys.argv[1:] if a != "--dry-run"]
root = Path(args[0] if args else "reports/learners").resolve()
cfg = R._compose("reproduce", ["experiment=learners", "data=synthetic"])
cfg = OmegaConf.merge(cfg, {"paths": {"root": str(root)}})
ds = R.dataset_from_config(cfg.data)
cfg = OmegaConf.merge(cfg, {"data": {"path": str(Path(cfg.data.path).resolve())}, "models": ["idm"]})
cfg = R.device_to_jobs(cfg)
commands = []
sweep.run_in_groups = lambda cmds, env: commands.extend(cmds)
sweep.collect = lambda jobs, runs, name: {}
R.calibrate_stage(cfg, ds, root / "runs")
if not commands:
    sys.exit("IDM's jobs are all finished with these inputs: nothing to start")
cmd = [*commands[0], "hydra.launcher.n_jobs=1"]
print("starting:" if "--dry-run" not in sys.argv else "would start:", " ".join(cmd), flush=True)
if "--dry-run" in sys.argv:
    sys.exit(0)
proc = subprocess.Popen(cmd, env=sweep.sweep_env(cfg.threads), stdin=subprocess.DEVNULL,
                        start_new_session=True, cwd=Path.cwd())
print(f"process group {os.getpgid(proc.pid)}", flush=True)
