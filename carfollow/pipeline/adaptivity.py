"""Section 6.3: pre-trained DDPG agents retrained on other drivers (Figure 10).

Three drivers are drawn (seeded); each one's trained agent is retrained on two other drivers and,
for completeness, on itself. As in the paper, the replay buffer starts empty, so the first
``replay_start`` steps explore without learning. The nine retrainings run as batched trainers,
split over ``workers`` processes (one trainer each); each retraining has its own id
``source>target`` so that its random streams differ from the others' and do not depend on the split.

What the retrained agent starts from: the actor and the critic of the episode the source run kept
(both in its policy checkpoint; for a checkpoint of an older version, which holds the actor only,
the critic of the source run's last episode from its saved trainer state). Target networks start
as copies; Adam and the replay memory start fresh.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

from .. import fingerprint as fp
from ..data.dataset import Dataset
from ..ledger import write_atomic
from ..models.checkpoint import content_hash, load_checkpoint
from ..models.ddpg.config import DDPGConfig
from ..models.ddpg.networks import mlp_views
from ..models.ddpg.trainer import BatchTrainer
from ..runtime import prepare_process

log = logging.getLogger(__name__)


def pick_runs(drivers: list[str], n_sources: int, seed: int) -> list[tuple[str, str]]:
    """(source, target) pairs: each source with two other drivers, then itself."""
    rng = np.random.default_rng(seed)
    n_sources = min(n_sources, len(drivers))
    sources = [drivers[i] for i in sorted(rng.choice(len(drivers), n_sources, replace=False))]
    runs = []
    for s in sources:
        others = [d for d in drivers if d != s]
        targets = [others[i] for i in sorted(rng.choice(len(others), min(2, len(others)), replace=False))]
        runs += [(s, t) for t in targets] + [(s, s)]
    return runs


def _agent_rows(state: dict) -> list[tuple[str, int]]:
    drivers = list(state["drivers"])
    return list(zip(drivers, [int(s) for s in state.get("seeds", [state["seed"]] * len(drivers))]))


def _source_train_state_path(policy_path: Path, driver: str) -> Path:
    """The saved trainer state that trained ``driver`` with the policy's seed: the one the policy
    checkpoint names, else the one beside its folder (a job of one seed) or its job's (several)."""
    payload = load_checkpoint(policy_path)
    agent = (driver, int(payload.get("seed", 0)))
    named = Path(payload.get("train_state", {}).get("path", ""))
    candidates = [named] if named.name else []
    for folder in (Path(policy_path).parent.parent / "train_state", Path(policy_path).parent.parent.parent / "train_state"):
        candidates += sorted(folder.glob("*.pt"))
    for path in candidates:
        if path.is_file() and agent in _agent_rows(load_checkpoint(path)["state"]):
            return path
    raise FileNotFoundError(f"{Path(policy_path).parent.parent}: no trainer state holds driver {driver!r} seed {agent[1]}")


def _source_train_state(policy_path: Path, driver: str) -> tuple[dict, int]:
    """The saved trainer state that trained ``driver`` (with the policy's seed), and its row in it."""
    state = load_checkpoint(_source_train_state_path(policy_path, driver))["state"]
    seed = int(load_checkpoint(policy_path).get("seed", 0))
    return state, _agent_rows(state).index((driver, seed))


def _load_source_weights(trainer: BatchTrainer, runs: list[tuple[str, str]], checkpoints: dict[str, str]) -> None:
    params = trainer.learner.params
    layout = trainer.layout
    for k, (source, _) in enumerate(runs):
        payload = load_checkpoint(checkpoints[source])
        if "critic" in payload:  # the kept episode's critic, saved with its actor
            params[k, layout.critic_cols] = payload["critic"]["params"][0]
        else:  # a checkpoint of an older version: the source run's last critic
            state, row = _source_train_state(Path(checkpoints[source]), source)
            params[k, layout.critic_cols] = state["learner"]["params"][row, layout.critic_cols]
        selected = payload["state"]["actor"]
        actor = mlp_views(params[:, layout.actor_cols], layout.actor)
        actor.W1[k].copy_(selected["hidden.weight"][0])
        actor.b1[k].copy_(selected["hidden.bias"][0])
        actor.W2[k].copy_(selected["out.weight"][0])
        actor.b2[k].copy_(selected["out.bias"][0])
    trainer.learner.targets.copy_(params)
    trainer.reference["initial"] = trainer._score(trainer.policy())


def split_runs(runs: list[tuple[str, str]], ds: Dataset, workers: int) -> list[list[tuple[str, str]]]:
    """The retrainings in at most ``workers`` groups of about equal work (the target's samples),
    each group in pick order. Agents train independently of who else is in their batch, so the
    grouping changes the wall time, not the results (tests/test_ddpg.py checks that)."""
    groups: list[list[int]] = [[] for _ in range(max(1, min(workers, len(runs))))]
    load = [0] * len(groups)
    samples = {t: sum(len(p) for p in ds.select(t, split="calibration").periods) for _, t in runs}
    for i in sorted(range(len(runs)), key=lambda i: -samples[runs[i][1]]):
        g = load.index(min(load))
        groups[g].append(i)
        load[g] += samples[runs[i][1]]
    return [[runs[i] for i in sorted(g)] for g in groups if g]


def _state_path(out: Path, runs: list[tuple[str, str]]) -> Path:
    """A group's saved trainer state, named by the retrainings it holds: a different split (another
    ``workers``) names other files, and resumes none of these."""
    key = hashlib.sha1(" ".join(f"{s}>{t}" for s, t in runs).encode()).hexdigest()[:10]
    return out / f"train_state-{key}.pt"


def _retrain(runs: list[tuple[str, str]], ds: Dataset, checkpoints: dict[str, str], sources: str, episodes: int,
             seed: int, state_path: Path, log_dir: Path, threads: int, progress: bool, worker: bool) -> list[dict]:
    """One batched trainer over ``runs``; returns one record per run (the curves of Figure 10).
    In a ``worker`` process (the retrainings split) it sets its own threads and logging."""
    if worker:
        prepare_process(threads)
        # like the parent's log lines, to the terminal and a file beside the state; force: a reused
        # worker still holds the handlers of an earlier call
        state_path.parent.mkdir(parents=True, exist_ok=True)
        logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s][%(levelname)s] - %(message)s",
                            handlers=[logging.StreamHandler(), logging.FileHandler(state_path.with_suffix(".log"))],
                            force=True)
    sources_path = state_path.with_suffix(".sources")
    if state_path.exists() and (not sources_path.exists() or sources_path.read_text() != sources):
        stale = state_path.with_suffix(".pt.stale")
        log.info("adaptivity: %s was not trained from these source models; kept as %s, starting afresh",
                 state_path, stale.name)
        state_path.replace(stale)
    ids = [f"{s}>{t}" for s, t in runs]
    periods = [replace(p, driver=f"{s}>{t}") for s, t in runs for p in ds.select(t).periods]
    data = Dataset(periods, name=ds.name, source=ds.source, dt=ds.dt)
    first = load_checkpoint(checkpoints[runs[0][0]])
    # every retraining runs its episodes out (nothing is selected: Figure 10 draws the curves), on
    # all of the target's calibration periods
    saved = {k: v for k, v in first["ddpg_config"].items() if k in DDPGConfig.__dataclass_fields__}
    model_cfg = replace(DDPGConfig(**saved), episodes=episodes, selection="last",
                        max_agents_per_batch=max(len(runs), 1), name=f"{first['ddpg_config']['name']}_adapt")
    trainer = BatchTrainer(model_cfg, ids, data, seed, state_path, log_dir=log_dir, progress=progress, holdout=0.0)
    if not state_path.exists():
        _load_source_weights(trainer, runs, checkpoints)
        state_path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(sources_path, sources)
    log.info("adaptivity: %d retrainings of %s for %d episodes (%s)", len(runs), model_cfg.name, episodes,
             ", ".join(ids))
    trainer.run(resume=True)
    records = []
    for k, (s, t) in enumerate(runs):
        init = {split: m[k] for split, m in trainer.reference["initial"].items()}
        hist = trainer.history[k]
        rec = {"source": s, "target": t}
        for split, key in (("calibration", ""), ("validation", "validation_")):
            for metric in ("spacing_rmspe", "speed_rmspe"):
                rec[key + metric] = [init[split][metric]] + [h[split][metric] for h in hist]
        records.append(rec)
    return records


def run_adaptivity(ds: Dataset, fitted: dict, cfg, seed: int, out: Path, log_dir: Path, threads: int = 1,
                   progress: bool = True) -> dict:
    """``fitted``: the DDPG model's entry of the calibration stage (checkpoints per driver).
    ``cfg.workers`` processes share the retrainings, each with ``threads`` torch threads."""
    out = Path(out)
    result_path = out / "adaptivity.json"
    checkpoints = fitted["checkpoints"]
    runs = pick_runs(ds.drivers, cfg.n_drivers, seed)
    # Reuse only what was trained from these source models (the selected actors and the critics
    # in their trainers' states): a re-fit source means a new start.
    source_files = {Path(checkpoints[s]) for s, _ in runs} | {
        _source_train_state_path(Path(checkpoints[s]), s) for s, _ in runs
        if "critic" not in load_checkpoint(checkpoints[s])}
    # and the data they retrain on, the seed, and the code (resumed states too must match these)
    sources = " ".join([content_hash(sorted(source_files)), fp.data_digest(ds.source), f"seed={seed}",
                        fp.code_version([__name__])])
    if result_path.exists():
        saved = json.loads(result_path.read_text())
        if saved.get("sources") == sources and saved.get("episodes") == cfg.episodes:
            return saved
        log.info("adaptivity: %s records other source models, data, seed, code or another episode count "
                 "(re-fitted since, changed settings, or another version); training on from the saved states "
                 "that match", result_path)
    out.mkdir(parents=True, exist_ok=True)
    groups = split_runs(runs, ds, cfg.workers)
    states = [_state_path(out, g) for g in groups]
    ignored = sorted(set(out.glob("train_state*.pt")) - set(states))
    if ignored:
        log.info("adaptivity: not resuming %s (saved for another split of the retrainings, e.g. another "
                 "adaptivity.workers)", ", ".join(p.name for p in ignored))
    jobs = [(g, ds.select(sorted({t for _, t in g})), checkpoints, sources, cfg.episodes, seed, state,
             log_dir, threads, progress, len(groups) > 1) for g, state in zip(groups, states)]
    if len(groups) == 1:
        parts = [_retrain(*jobs[0])]
    else:
        from joblib import Parallel, delayed

        log.info("adaptivity: %d retrainings in %d processes (%s); their logs: %s", len(runs), len(groups),
                 " | ".join(str(len(g)) for g in groups), out / "train_state-*.log")
        parts = Parallel(n_jobs=len(groups), backend="loky")(delayed(_retrain)(*job) for job in jobs)
    by_run = {(r["source"], r["target"]): r for part in parts for r in part}
    records = [by_run[r] for r in runs]
    first = load_checkpoint(checkpoints[runs[0][0]])
    result = {"model": f"{first['ddpg_config']['name']}_adapt", "episodes": cfg.episodes, "runs": records,
              "sources": sources, "workers": len(groups),
              "note": "curves are on the target driver's retraining (calibration) periods; episode 0 is the "
                      "source model before retraining"}
    write_atomic(result_path, json.dumps(result, indent=2))  # its presence means the stage finished
    return result
