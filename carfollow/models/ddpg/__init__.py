"""Model kind ``ddpg``: the paper's DDPG car-following agents (DDPGs, DDPGv, DDPGvRT, DDPGsRT).

Hand-written (no RL library): :mod:`.env` (replay environment over the simulator's kinematics),
:mod:`.buffer` (replay memory), :mod:`.noise` (OU exploration), :mod:`.streams` (per-agent random
numbers), :mod:`.networks` (actor/critic), :mod:`.agent` (the update, Adam, Polyak),
:mod:`.trainer` (the Section 5.4 protocol, checkpoints, logging). ``fit`` trains every driver of
a task, up to ``max_agents_per_batch`` of them at a time in one batched trainer.
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..checkpoint import load_checkpoint
from ..registry import FitTask, ModelKind, register
from .config import DDPGConfig, check_config
from .networks import DDPGPolicy, batched_mlp_from_state
from .trainer import BatchTrainer, config_changes

log = logging.getLogger("carfollow.ddpg")


def _as_config(model) -> DDPGConfig:
    if isinstance(model, DDPGConfig):
        return model
    if isinstance(model, dict):
        return DDPGConfig(**model)
    raise TypeError(f"ddpg expects a DDPGConfig, got {type(model).__name__}")


def _finished(path: Path, cfg: DDPGConfig) -> bool:
    """A policy checkpoint that already holds this config's full run."""
    if not path.exists():
        return False
    payload = load_checkpoint(path)
    return (int(payload.get("episodes_done", 0)) == cfg.episodes
            and not config_changes(dict(payload.get("ddpg_config", {})), cfg))


def fit(task: FitTask) -> dict[str, Path]:
    """Train every driver of ``task`` (``max_agents_per_batch`` at a time, in lockstep), resuming
    interrupted batches and skipping finished ones unless ``task.force``. ``task.extra`` may hold
    ``ddpg_on_episode``: a callable ``(trainer, episodes_done)`` run after each saved episode."""
    cfg = check_config(_as_config(task.model))
    drivers = [str(d) for d in task.drivers]
    n = cfg.max_agents_per_batch
    on_episode = task.extra.get("ddpg_on_episode")
    for i in range(0, len(drivers), n):
        chunk = drivers[i:i + n]
        paths = {d: task.checkpoint_path(d) for d in chunk}
        if not task.force and all(_finished(p, cfg) for p in paths.values()):
            log.info("ddpg batch %d (%s): finished checkpoints exist, skipping (force=true to redo)",
                     i // n, ", ".join(chunk))
            continue
        trainer = BatchTrainer(cfg, chunk, task.data, task.seed, task.out_dir / "train_state" / f"batch-{i // n}.pt",
                               policy_paths=paths, log_dir=task.log_dir, config_yaml=task.config_yaml,
                               progress=task.progress, on_episode=on_episode)
        trainer.run(resume=not task.force)
    return {d: task.checkpoint_path(d) for d in drivers}


def load(payload: dict) -> DDPGPolicy:
    net = payload["network"]
    actor = batched_mlp_from_state(payload["state"]["actor"])
    return DDPGPolicy(actor, net["history"], net["max_acc"], net.get("state_scale", None) or (10.0, 1.0, 20.0))


KIND = register(ModelKind("ddpg", DDPGConfig, fit, load,
                          required=("network.history", "network.max_acc", "state.actor")))

__all__ = ["KIND", "BatchTrainer", "DDPGConfig", "DDPGPolicy", "fit", "load"]
