"""How long the paper's whole DDPG sweep (4 variants x 20 drivers x 3 seeds, 60 episodes) takes on
one device, from a few episodes of each variant at full scale, extrapolated per episode.

    python experiments/gpu_sweep_probe.py --device cuda --episodes 2 --budget 300 --out runs/probe

Each variant runs as the pipeline would run it: one ``carfollow.train`` job (in-process) with
``driver=all seeds=[0,1,2]``, ``device=<device>``, and all 60 agents in one lockstep trainer
(``model.max_agents_per_batch=60``), for ``--episodes`` episodes instead of 60, on data of the
full profile's shape: ``--data standin`` (default) writes 20 drivers x 100 periods of 25 s
(70 calibration / 30 validation; an episode is then the issue's ~15 000 steps per agent, 18 M
agent-steps per variant-seed over 60 episodes) from experiments/bench_ddpg.py's deterministic
stand-in periods, in a second; ``--data synthetic`` uses the package's own generator, realistic
drivers but minutes of CPU to generate (too long for a 10-minute device check).

Figures per variant, from the job: the seconds of each episode (the trainer's history: the
episode's environment steps and updates), what else each episode cost (scoring on the three
splits and the saved state: the job's fit time less the episodes), and the job's end (scoring
for metrics.json). Extrapolation to the full run: episode 1 (replay start inside it) + 59 x the
mean of the later episodes + 60 x the per-episode rest + the end. Variants not reached within
``--budget`` seconds are estimated from the measured variant of the same shape (DDPGs from
DDPGv, DDPGsRT from DDPGvRT) and marked so. Prints a table; writes ``gpu_sweep_probe.json``
under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VARIANTS = ("ddpg_vrt", "ddpg_srt", "ddpg_v", "ddpg_s")  # the expensive shapes first
SAME_SHAPE = {"ddpg_s": "ddpg_v", "ddpg_v": "ddpg_s", "ddpg_srt": "ddpg_vrt", "ddpg_vrt": "ddpg_srt"}
FULL_EPISODES = 60


def compose(overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from carfollow.train import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return hydra_compose(config_name="train", overrides=overrides)


def standin_data(root: Path, drivers: int = 20, periods: int = 100, length: int = 251) -> Path:
    """The full profile's shape from deterministic stand-in periods (written once)."""
    from dataclasses import replace

    sys.path.insert(0, str(ROOT / "experiments"))
    from bench_ddpg import synthetic_periods

    from carfollow.data import Dataset

    path = root / f"standin-d{drivers}-p{periods}.parquet"
    if not path.exists():
        rows = [replace(p, split="calibration" if i < periods * 7 // 10 else "validation")
                for k in range(drivers) for i, p in enumerate(synthetic_periods(f"d{k:02d}", periods, length, k))]
        Dataset(rows).save(path)
    return path


def data_overrides(args) -> list[str]:
    if args.data == "synthetic":
        return ["data=synthetic", "data.generate=true"]
    return ["data=custom", f"data.path={standin_data(Path(args.root))}"]


def probe(model: str, args) -> dict:
    from carfollow.models import load_checkpoint
    from carfollow.train import run

    overrides = [f"model={model}", "driver=all", "seeds=[0,1,2]", f"device={args.device}", *data_overrides(args),
                 f"paths.root={args.root}", "progress=false", f"threads={args.threads}",
                 f"model.episodes={args.episodes}", "model.max_agents_per_batch=60", "force=true", *args.set]
    cfg = compose(overrides)
    from carfollow.pipeline.source import dataset_from_config

    dataset_from_config(cfg.data)  # generated once, before the clock runs
    out = Path(args.root) / "probe" / model
    t0 = time.perf_counter()
    result = run(cfg, out)
    wall = time.perf_counter() - t0
    seed0 = result["per_seed"]["0"]
    history = load_checkpoint(next(iter(seed0["checkpoints"].values())))["history"]
    episodes = [e["seconds"] for e in history]
    steps = [sum(load_checkpoint(p)["history"][i]["steps"] for s in result["per_seed"].values()
                 for p in s["checkpoints"].values()) for i in range(len(episodes))]
    fit = seed0["fit_seconds"] * len(result["per_seed"])  # the job's fit time (shared out per seed)
    rest = max(fit - sum(episodes), 0.0) / len(episodes)
    later = episodes[1:] or episodes
    mean_later = sum(later) / len(later)
    end = max(wall - fit, 0.0)
    full = episodes[0] + (FULL_EPISODES - 1) * mean_later + FULL_EPISODES * rest + end
    return {"model": model, "measured": True, "episode_seconds": episodes, "agent_steps": steps,
            "agent_steps_per_s": [n / s for n, s in zip(steps, episodes)], "rest_per_episode_s": rest,
            "end_s": end, "job_wall_s": wall, "full_run_s": full}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per variant (at least 2: the first "
                                                                  "holds replay start)")
    ap.add_argument("--budget", type=float, default=300.0, help="seconds; no new variant starts after them")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--root", type=Path, default=Path("runs/gpu-probe"), help="data and job folders")
    ap.add_argument("--out", type=Path, default=Path("."), help="where gpu_sweep_probe.json goes")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--data", choices=("standin", "synthetic"), default="standin")
    ap.add_argument("--set", nargs="*", default=[], help="further train overrides (a smaller smoke run: "
                                                          "data.synth.drivers=2 model.replay_start=100 ...)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    from carfollow.runtime import resolve_device

    device = resolve_device(args.device, "--device")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    start = time.perf_counter()
    rows: dict[str, dict] = {}
    for model in args.variants:
        spent = time.perf_counter() - start
        guess = max((r["job_wall_s"] for r in rows.values()), default=0.0)
        if rows and spent + guess > args.budget:
            print(f"{model}: not run ({spent:.0f} s of the {args.budget:.0f} s budget spent)", flush=True)
            continue
        rows[model] = probe(model, args)
        args.out.mkdir(parents=True, exist_ok=True)  # what is measured so far, should the call be cut short
        (args.out / "gpu_sweep_probe.json").write_text(json.dumps({"partial": True, "variants": rows}, indent=2))
        r = rows[model]
        print(f"{model}: episodes {', '.join(f'{s:.1f}' for s in r['episode_seconds'])} s "
              f"({', '.join(f'{x:.0f}' for x in r['agent_steps_per_s'])} agent-steps/s), rest "
              f"{r['rest_per_episode_s']:.1f} s/episode, end {r['end_s']:.1f} s -> full run "
              f"{r['full_run_s'] / 60:.1f} min", flush=True)
    for model in args.variants:
        if model not in rows and SAME_SHAPE[model] in rows:
            rows[model] = {**rows[SAME_SHAPE[model]], "model": model, "measured": False,
                           "estimated_from": SAME_SHAPE[model]}
    total = sum(r["full_run_s"] for r in rows.values())
    print(f"\nfull-scale 3-seed DDPG sweep on {device} ({name}), from {args.episodes} episodes per variant "
          f"({args.data} data), 60 agents per trainer, variants one after the other:")
    print(f"{'variant':<10} {'episode 1 s':>12} {'later ep. s':>12} {'agent-steps/s':>14} {'full run min':>13}")
    for model in args.variants:
        if model not in rows:
            print(f"{model:<10} {'not measured':>12}")
            continue
        r = rows[model]
        later = r["episode_seconds"][1:] or r["episode_seconds"]
        note = "" if r["measured"] else f"  (as {r['estimated_from']})"
        print(f"{model:<10} {r['episode_seconds'][0]:>12.1f} {sum(later) / len(later):>12.1f} "
              f"{r['agent_steps_per_s'][-1]:>14.0f} {r['full_run_s'] / 60:>13.1f}{note}")
    complete = all(m in rows for m in VARIANTS)
    print(f"{'sweep':<10} {'':>12} {'':>12} {'':>14} {total / 60:>13.1f}"
          f"{'' if complete else '  (variants missing: not the whole sweep)'}")
    if args.set:
        print(f"(shrunk with --set {' '.join(args.set)}: not the paper's scale, no verdict on the 20-minute goal)")
    else:
        print(f"goal: the whole DDPG sweep, 3 seeds, under 20 minutes on one H100; on this {name}: "
              + ("met" if complete and total < 1200 else "NOT met" if complete else "undecided"))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gpu_sweep_probe.json").write_text(json.dumps(
        {"device": str(device), "device_name": name, "episodes": args.episodes, "variants": rows,
         "sweep_minutes": total / 60, "complete": complete, "set": args.set, "torch": torch.__version__, "data": args.data},
        indent=2))


if __name__ == "__main__":
    main()
