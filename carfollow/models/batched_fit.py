"""The fit loop of kinds that train every driver's network together in one batch (NNa, RNN)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from .checkpoint import save_checkpoint
from .registry import FitTask, driver_seed, safe_name

log = logging.getLogger(__name__)


def fit_batched(tasks: list[FitTask], kind: str, train: Callable, checkpoint_state: Callable[[object, int], dict]
                ) -> list[dict[str, Path]]:
    """Skip fitted drivers, train the rest of every task (tasks that differ in seed: drivers x
    seeds) as one batch on the tasks' device (``train(groups, seeds, cfg, progress, writers, desc,
    holdouts, device) -> (net, logs)``: each driver trains on its calibration periods less the run's
    selection slice and stops early on the slice), and save model ``m``'s ``checkpoint_state(net,
    m)`` (as CPU tensors, whatever the device); one dict per task."""
    from torch.utils.tensorboard import SummaryWriter

    cfg = tasks[0].model
    outs, todo = [], []  # todo: (task index, driver)
    for i, task in enumerate(tasks):
        done, pending = task.pending()
        outs.append(done)
        todo += [(i, d) for d in pending]
    if not todo:
        return outs
    splits = [tasks[i].selection_split(d) for i, d in todo]
    writers = [SummaryWriter(str(tasks[i].log_dir / safe_name(d))) for i, d in todo]
    try:
        net, logs = train([fit for fit, _ in splits], [driver_seed(tasks[i].seed, d) for i, d in todo], cfg,
                          tasks[0].progress, writers, desc=cfg.name, holdouts=[hold for _, hold in splits],
                          device=tasks[0].device)
    finally:
        for w in writers:
            w.close()
    for m, (i, driver) in enumerate(todo):
        task = tasks[i]
        summary = ", ".join(f"{k} {v:.5g}" for k, v in logs[m].items())
        log.info("%s %s seed %d: %s", cfg.name, driver, task.seed, summary)
        outs[i][driver] = save_checkpoint(task.checkpoint_path(driver), kind, checkpoint_state(net, m),
                                          task.config_yaml, owner=task.owner(driver),
                                          training={k: float(v) for k, v in logs[m].items()},
                                          selection_holdout=task.selection_holdout, seed=task.seed)
    return outs
