"""Learning-phase speed of our DDPG trainer (K = 1 and K = 20 agents in lockstep) against
Stable-Baselines3 DDPG with the same settings, side by side in one run, on one thread.

    python experiments/bench_ddpg.py            # paper settings: replay start 7000, 3 repeats
    python experiments/bench_ddpg.py --quick    # replay start 1000, fewer timed steps, 1 repeat
    python experiments/bench_ddpg.py --device cuda                            # K = 20, 60, 240: GPU beside CPU
    python experiments/bench_ddpg.py --device cuda --history 10 --hidden 100  # the RT variants' shapes
    python experiments/bench_ddpg.py --device cpu                             # the CPU column alone

With ``--device`` the SB3 comparison is left out: the trainer runs at K = 20, 60 and 240 agents in
lockstep (``--agents``; 20 = the paper's drivers, 60 = 20 drivers x 3 seeds, one variant's whole
3-seed sweep in one trainer; 240 = four times that, where a GPU should stop being bound by kernel
launches) on that device and on the CPU (one thread), one timed learning episode
each after replay start, and the table gives agent-steps/s side by side (``--no-cpu``: the
device's column alone). The CPU episode is short (4 periods of 30 s, replay start 300) so that
K = 240 stays a minute or so; the agent-steps/s do not depend on the episode length once learning
runs. On CUDA the clock is read after ``torch.cuda.synchronize()``.

What is timed: agent-steps per second after replay start, i.e. one environment step plus one
DDPG update (Algorithm 1) per agent-step. Settings (DDPGv, Table 2): actor and critic with one
hidden layer of 30 ReLU units, Adam lr 5e-4, gamma 0.9, minibatch 256, replay memory 10000,
tau 0.01, OU noise (theta 0.15, sigma 0.2, dt 1), one gradient step per environment step.

Environment: our replay environment (``carfollow.models.ddpg.env.ReplayEnv``, which moves the
follower through ``carfollow.sim.simulator.kinematic_step``) on the same deterministic synthetic
periods for both; SB3 sees it through a minimal ``gymnasium.Env`` wrapper with K = 1 (a period
end is a truncation, a collision a termination). Targets: ours K=1 >= 2x SB3 per agent-step,
ours K=20 >= 10x SB3 per agent-step. stable-baselines3 and gymnasium are an optional extra
(``pip install -e .[bench]``); the package never imports them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import ClassVar

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from carfollow.data import Dataset, Period
from carfollow.models.ddpg.config import DDPGConfig
from carfollow.models.ddpg.env import ReplayEnv
from carfollow.models.ddpg.trainer import BatchTrainer
from carfollow.runtime import prepare_process

TARGET_K1, TARGET_K20 = 2.0, 10.0


def synthetic_periods(driver: str, n_periods: int, length: int, seed: int) -> list[Period]:
    """Deterministic stand-in periods: a smoothly varying leader and a follower that tracks it
    with a lag (realism does not matter for timing, only shapes and lengths do)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_periods):
        t = np.arange(length) * 0.1
        vl = 12 + 3 * np.sin(0.15 * t + rng.uniform(0, 2 * np.pi)) + np.cumsum(rng.normal(0, 0.02, length))
        vl = np.clip(vl, 0.5, None)
        vf = np.concatenate([np.full(10, vl[0]), vl[:-10]])
        gap = 20 + np.cumsum(vl - vf) * 0.1
        out.append(Period(driver, f"{driver}-p{i}", "calibration", vl, vf, gap))
    return out


def dataset(n_agents: int, n_periods: int, length: int) -> Dataset:
    return Dataset([p for k in range(n_agents) for p in synthetic_periods(f"b{k:02d}", n_periods, length, k)])


def ddpg_config(replay_start: int) -> DDPGConfig:
    # every period trained on (no selection slice), as the benchmark was first measured
    return DDPGConfig(name="ddpg_v", reward="speed", history=1, hidden=30, replay_start=replay_start, selection="last")


def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def time_ours(n_agents: int, replay_start: int, timed_steps: int, n_periods: int, length: int,
              device: str = "cpu", history: int = 1, hidden: int = 30) -> dict:
    """Agent-steps/s of whole episodes run after every agent has passed replay start."""
    ds = dataset(n_agents, n_periods, length)
    # history > 1: the RT variants' critic, which also reads the earlier actions (DDPGvRT)
    cfg = replace(ddpg_config(replay_start), history=history, hidden=hidden, critic_action_history=history > 1,
                  max_agents_per_batch=max(n_agents, 20))
    trainer = BatchTrainer(cfg, ds.drivers, ds, seed=0,
                           state_path=Path("/nonexistent/never-written.pt"), progress=False, holdout=0.0,
                           device=device)
    while int(trainer.steps.min()) < replay_start:  # random policy, filling the memory: not timed
        trainer.run_episode()
    steps, seconds, cpu = 0, 0.0, 0.0
    while steps < timed_steps * n_agents:
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        stats = trainer.run_episode()
        _sync(device)
        seconds += time.perf_counter() - t0
        cpu += time.process_time() - c0
        steps += int(stats["steps"].sum())
        assert int(stats["updates"].sum()) == int(stats["steps"].sum()), "timed steps must all learn"
    return {"agent_steps": steps, "seconds": seconds, "cpu_seconds": cpu, "rate": steps / seconds,
            "cpu_rate": steps / cpu}


def make_gym_env(periods: list[Period], reward: str = "speed"):
    import gymnasium as gym
    from gymnasium import spaces

    class ReplayGym(gym.Env):
        """One follower replaying its periods; an episode of the gym is one period."""

        metadata: ClassVar[dict] = {}

        def __init__(self):
            self.env = ReplayEnv([periods], reward=reward, history=1)
            self.observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
            self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
            self.env.start_episode()

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            if not bool(self.env.active[0]):
                self.env.start_episode()
            return self.env.state[0].numpy().copy(), {}

        def step(self, action):
            a = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(1))
            st = self.env.step(a)
            return (st.next_state[0].numpy().copy(), float(st.reward[0]), bool(st.terminated[0]),
                    bool(st.truncated[0]), {})

    return ReplayGym()


def time_sb3(replay_start: int, timed_steps: int, n_periods: int, length: int) -> dict:
    from stable_baselines3 import DDPG
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    env = make_gym_env(synthetic_periods("b00", n_periods, length, 0))
    noise = OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.2 * np.ones(1), theta=0.15, dt=1.0)
    model = DDPG("MlpPolicy", env, learning_rate=5e-4, buffer_size=10000, learning_starts=replay_start,
                 batch_size=256, tau=0.01, gamma=0.9, train_freq=1, gradient_steps=1, action_noise=noise,
                 policy_kwargs={"net_arch": [30]}, device="cpu", seed=0, verbose=0)
    model.learn(total_timesteps=replay_start)  # random policy, filling the memory: not timed
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=timed_steps, reset_num_timesteps=False)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"agent_steps": timed_steps, "seconds": seconds, "cpu_seconds": cpu, "rate": timed_steps / seconds,
            "cpu_rate": timed_steps / cpu}


def device_table(args) -> None:
    """``--device``: agent-steps/s at each K on the device beside the CPU's."""
    from carfollow.runtime import resolve_device

    device = str(resolve_device(args.device, "--device"))
    on_gpu = torch.device(device).type != "cpu"
    name = torch.cuda.get_device_name(device) if on_gpu else "CPU"
    replay_start = args.replay_start or 300
    n_periods, length = 4, 301  # 1200 steps per episode: replay start, then ~900 learning steps
    rows = []
    for K in args.agents:
        row = {"K": K}
        # one learning episode: all of it past replay start, whatever the episode's length
        steps = args.steps or (n_periods * (length - 1) - replay_start)
        if on_gpu:
            row[device] = time_ours(K, replay_start, steps, n_periods, length, device, args.history, args.hidden)
        if not on_gpu or (not args.no_cpu and (args.cpu_agents is None or K in args.cpu_agents)):
            row["cpu"] = time_ours(K, replay_start, steps, n_periods, length, "cpu", args.history, args.hidden)
        rows.append(row)
        print(f"K={K}: " + ", ".join(f"{d} {r['rate']:.0f} agent-steps/s" for d, r in row.items() if d != "K"),
              flush=True)
    print(f"\nDDPG learning phase, history {args.history}, {args.hidden} hidden units, minibatch 256, one update per "
          f"agent-step; torch {torch.__version__}; device {device} ({name}); CPU column: one thread, load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    head = f"{'K':>5} {'CPU agent-steps/s':>18}"
    if on_gpu:
        head += f" {device + ' agent-steps/s':>20} {'vs CPU':>8}"
    print(head)
    for row in rows:
        line = f"{row['K']:>5} " + (f"{row['cpu']['rate']:>18.0f}" if "cpu" in row else f"{'-':>18}")
        if on_gpu:
            ratio = f"{row[device]['rate'] / row['cpu']['rate']:.1f}x" if "cpu" in row else "-"
            line += f" {row[device]['rate']:>20.0f} {ratio:>8}"
        print(line)
    if args.json:
        args.json.write_text(json.dumps({"device": device, "device_name": name, "history": args.history,
                                         "hidden": args.hidden, "replay_start": replay_start,
                                         "load_average": os.getloadavg()[0], "rows": rows}, indent=2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", help="cpu, cuda or cuda:N: our trainer at K = --agents on it beside the CPU "
                                     "(no SB3)")
    ap.add_argument("--agents", type=int, nargs="+", default=[20, 60, 240], help="K with --device")
    ap.add_argument("--history", type=int, default=1, help="with --device: states per window (10: RT variants)")
    ap.add_argument("--hidden", type=int, default=30, help="with --device: hidden units (100: RT variants)")
    ap.add_argument("--no-cpu", action="store_true", help="with --device cuda: leave the CPU column out")
    ap.add_argument("--cpu-agents", type=int, nargs="+", help="with --device cuda: the K of --agents that get a "
                                                              "CPU figure (default all)")
    ap.add_argument("--quick", action="store_true", help="replay start 1000, fewer timed steps, 1 repeat")
    ap.add_argument("--replay-start", type=int, help="random-policy steps before learning (default 7000; quick 1000)")
    ap.add_argument("--steps", type=int, help="timed agent-steps per agent (default 5000; quick 1500)")
    ap.add_argument("--repeats", type=int, help="interleaved repetitions, the median is reported (default 3; quick 1)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    if args.device:
        prepare_process(1)
        return device_table(args)
    replay_start = args.replay_start or (1000 if args.quick else 7000)
    steps = args.steps or (1500 if args.quick else 5000)
    repeats = args.repeats or (1 if args.quick else 3)
    n_periods, length = 10, 301  # 3000 steps per episode
    prepare_process(1)  # one thread; freed memory kept for reuse, as in the pipeline

    runs: dict[str, list[dict]] = {"ours K=1": [], "ours K=20": [], "SB3 DDPG": []}
    for r in range(repeats):
        runs["SB3 DDPG"].append(time_sb3(replay_start, steps, n_periods, length))
        runs["ours K=1"].append(time_ours(1, replay_start, steps, n_periods, length))
        runs["ours K=20"].append(time_ours(20, replay_start, max(steps // 2, 1), n_periods, length))
        print(f"repeat {r + 1}/{repeats}: " + ", ".join(f"{k} {v[-1]['rate']:.0f}/s" for k, v in runs.items()),
              flush=True)

    rate = {k: statistics.median(x["rate"] for x in v) for k, v in runs.items()}
    cpu_rate = {k: statistics.median(x["cpu_rate"] for x in v) for k, v in runs.items()}
    sb3, sb3_cpu = rate["SB3 DDPG"], cpu_rate["SB3 DDPG"]
    load = os.getloadavg()[0]
    print(f"\nDDPG learning phase, one thread, torch {torch.__version__}, replay start {replay_start}, "
          f"median of {repeats}; load average {load:.1f} on {os.cpu_count()} cores")
    print("wall clock (the figures); CPU time of this process beside them (robust to other jobs on the machine)")
    print(f"{'implementation':<12} {'agent-steps/s':>14} {'us/agent-step':>14} {'vs SB3':>8} "
          f"{'CPU steps/s':>12} {'vs SB3':>8}")
    for k in ("SB3 DDPG", "ours K=1", "ours K=20"):
        print(f"{k:<12} {rate[k]:>14.0f} {1e6 / rate[k]:>14.1f} {rate[k] / sb3:>7.2f}x "
              f"{cpu_rate[k]:>12.0f} {cpu_rate[k] / sb3_cpu:>7.2f}x")
    r1, r20 = rate["ours K=1"] / sb3, rate["ours K=20"] / sb3
    print(f"\nratio ours K=1 / SB3 per agent-step:  {r1:.2f}x (target >= {TARGET_K1:.0f}x: "
          f"{'met' if r1 >= TARGET_K1 else 'NOT met'})")
    print(f"ratio ours K=20 / SB3 per agent-step: {r20:.2f}x (target >= {TARGET_K20:.0f}x: "
          f"{'met' if r20 >= TARGET_K20 else 'NOT met'})")
    if args.json:
        args.json.write_text(json.dumps({"replay_start": replay_start, "repeats": repeats, "load_average": load,
                                         "rates": rate, "cpu_rates": cpu_rate, "runs": runs, "ratio_k1": r1, "ratio_k20": r20}, indent=2))


if __name__ == "__main__":
    main()
