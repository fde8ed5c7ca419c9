"""Model kind ``ddpg``: the paper's DDPG car-following agents (DDPGs, DDPGv, DDPGvRT, DDPGsRT), and
TD3vRT (``algorithm: td3``, :mod:`.td3`; not in the paper's default run).

Hand-written (no RL library): :mod:`.env` (replay environment over the simulator's kinematics),
:mod:`.buffer` (replay memory), :mod:`.prioritized` (its prioritized variant, ``replay:
prioritized``: DDPGvRT-PER), :mod:`.noise` (OU exploration), :mod:`.streams` (per-agent random
numbers), :mod:`.networks` (actor/critic), :mod:`.agent` (the update, Adam, Polyak), :mod:`.td3`
(TD3's update), :mod:`.trainer` (the Section 5.4 protocol, checkpoints, logging). ``fit`` trains
every driver of a task, up to ``max_agents_per_batch`` of them at a time in one batched trainer.
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..checkpoint import check_owner, load_checkpoint
from ..registry import FitTask, ModelKind, register, safe_name
from .config import DDPGConfig, check_config, unread_keys
from .networks import DDPGPolicy, batched_mlp_from_state
from .trainer import BatchTrainer, config_changes

log = logging.getLogger("carfollow.ddpg")


def _as_config(model) -> DDPGConfig:
    if isinstance(model, DDPGConfig):
        return model
    if isinstance(model, dict):
        return DDPGConfig(**model)
    raise TypeError(f"ddpg expects a DDPGConfig, got {type(model).__name__}")


def _finished(path: Path, cfg: DDPGConfig, holdout: float, task: FitTask, driver: str) -> bool:
    """A policy checkpoint that already holds this config's full run. One found there must be the
    task's own (:func:`check_owner`), finished or not: a foreign one is refused, never overwritten."""
    if not path.exists():
        return False
    payload = load_checkpoint(path)
    check_owner(payload, task.owner(driver), path)
    return (int(payload.get("episodes_done", 0)) == cfg.episodes
            and float(payload.get("selection_holdout", 0.0)) == holdout
            and not config_changes(dict(payload.get("ddpg_config", {})), cfg))


def fit(task: FitTask) -> dict[str, Path]:
    """Train every driver of ``task`` (``max_agents_per_batch`` at a time, in lockstep), resuming
    interrupted batches and skipping finished ones unless ``task.force``. ``task.extra`` may hold
    ``ddpg_on_episode``: a callable ``(trainer, episodes_done)`` run after each saved episode."""
    return fit_many([task], task.out_dir)[0]


def fit_many(tasks: list[FitTask], state_dir: Path) -> list[dict[str, Path]]:
    """Train the agents of several tasks that differ only in seed (and output folder) together:
    agent = (driver, seed), ``max_agents_per_batch`` agents per lockstep trainer, the saved
    trainer states under ``state_dir / 'train_state'``. An agent's run is bitwise the one it has
    in a task of its own (tests/test_ddpg.py)."""
    first = tasks[0]
    cfg = check_config(_as_config(first.model))
    agents = [(t, str(d)) for t in tasks for d in t.drivers]
    n = cfg.max_agents_per_batch
    on_episode = first.extra.get("ddpg_on_episode")
    seeds = sorted({t.seed for t in tasks})
    for i in range(0, len(agents), n):
        chunk = agents[i:i + n]
        paths = [t.checkpoint_path(d) for t, d in chunk]
        label = ", ".join(d if len(seeds) == 1 else f"{d}/seed {t.seed}" for t, d in chunk)
        # every path checked (no short cut): a foreign checkpoint anywhere in the batch is refused
        finished = [] if first.force else [_finished(p, cfg, t.selection_holdout, t, d) for p, (t, d) in zip(paths, chunk)]
        if finished and all(finished):
            log.info("ddpg batch %d (%s): finished checkpoints exist, skipping (force=true to redo)", i // n, label)
            continue
        name = f"batch-{i // n}.pt" if len(seeds) == 1 else f"batch-{i // n}-seeds-{'-'.join(map(str, seeds))}.pt"
        trainer = BatchTrainer(cfg, [d for _, d in chunk], first.data, first.seed, Path(state_dir) / "train_state" / name,
                               policy_paths=paths, config_yaml=first.config_yaml, progress=first.progress,
                               on_episode=on_episode, seeds=[t.seed for t, _ in chunk],
                               holdout=first.selection_holdout, log_dirs=[t.log_dir / safe_name(d) for t, d in chunk],
                               owners=[t.owner(d) for t, d in chunk], device=first.device)
        trainer.run(resume=not first.force)
    return [{d: t.checkpoint_path(d) for d in t.drivers} for t in tasks]


def load(payload: dict) -> DDPGPolicy:
    net = payload["network"]
    actor = batched_mlp_from_state(payload["state"]["actor"])
    return DDPGPolicy(actor, net["history"], net["max_acc"], net.get("state_scale", None) or (10.0, 1.0, 20.0))


def stack(policies: list[DDPGPolicy]) -> DDPGPolicy | None:
    from ..stacking import stack_mlps

    first = policies[0]
    if len({(p.history, p.max_acc, p.state_scale) for p in policies}) != 1:
        return None
    net = stack_mlps([p.actor for p in policies])
    return None if net is None else DDPGPolicy(net, first.history, first.max_acc, first.state_scale)


KIND = register(ModelKind("ddpg", DDPGConfig, fit, load,
                          required=("network.history", "network.max_acc", "state.actor"), fit_many=fit_many,
                          labels={"ddpg_s": "DDPGs", "ddpg_v": "DDPGv", "ddpg_vrt": "DDPGvRT", "ddpg_srt": "DDPGsRT",
                                  "td3_vrt": "TD3vRT", "ddpg_vrt_per": "DDPGvRT-PER", "ddpg_v_h30": "DDPGv-H30"},
                          models=("ddpg_s", "ddpg_v", "ddpg_vrt", "ddpg_srt"), episodic=True,
                          reaction_time={"ddpg_srt": "ddpg_s"}, policy=DDPGPolicy, stack=stack,
                          extra_results={"selection": "carfollow.analysis.selection_rules:selection_rules"},
                          adaptive=True, unread=unread_keys))

__all__ = ["KIND", "BatchTrainer", "DDPGConfig", "DDPGPolicy", "fit", "fit_many", "load"]
