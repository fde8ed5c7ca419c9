"""The fit loop of kinds that train every driver's network together in one batch (NNa, RNN):
the tasks' drivers in, checkpoints out (:func:`fit_batched`), and the epoch loop with per-driver
early stopping between (:func:`train_epochs`)."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from tqdm.auto import tqdm

from ..progress import RateLog
from .checkpoint import save_checkpoint
from .nets import KeepBest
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


@dataclass(frozen=True)
class LossNames:
    """How one kind names its losses: ``train_<key>`` / ``best_holdout_<key>`` in the per-model
    logs (and checkpoints), ``train_tag`` and the hold-out dict's keys in TensorBoard."""

    key: str
    train_tag: str


def train_epochs(net: nn.Module, steps_per_epoch: Sequence[int], epochs: int, patience: int,
                 update: Callable[[], torch.Tensor], holdout: Callable[[], dict[str, torch.Tensor]],
                 has_holdout: Sequence[bool], names: LossNames, writers: Sequence | None = None, desc: str = "",
                 progress: bool = False, unit: str = "step", what: str = "network(s)",
                 logger: logging.Logger = log, show_loss: bool = False) -> list[dict]:
    """The epoch loop of M networks trained as one batch, each driver early-stopped on its own
    hold-out (the selection slice): returns the per-model logs, ``net`` left at each model's kept
    epoch (:class:`~carfollow.models.nets.KeepBest`).

    ``update()`` makes one optimiser step of every model and returns the ``(M,)`` training losses;
    model m's epoch ends every ``steps_per_epoch[m]`` updates (its mean loss over them is its
    train loss). At the end of anyone's epoch ``holdout()`` gives ``{tag: (M,) values}``, the first
    the stopping loss (used only where ``has_holdout[m]``; without a hold-out a model runs exactly
    ``epochs`` epochs), every one written to TensorBoard. Updates stop when every model is done or
    after the longest schedule; progress goes to a tqdm bar (``progress``) and a
    :class:`~carfollow.progress.RateLog` to ``logger``."""
    M = len(steps_per_epoch)
    total = max(s * epochs for s in steps_per_epoch)
    stopper = KeepBest(M, patience, epochs)
    done = stopper.done
    epoch = [0] * M
    running = torch.zeros(M, device=next(net.parameters()).device)
    logs = [{"epochs": 0, "best_epoch": 0, f"best_holdout_{names.key}": math.nan, f"train_{names.key}": math.nan}
            for _ in range(M)]
    bar = tqdm(total=total, desc=desc, unit=unit, disable=not progress, leave=False)
    tick = RateLog(logger, f"{desc}: {M} {what}", total, "updates", upper_bound=True)  # early stopping ends it sooner

    def where() -> str:
        return f"{max(epoch)} epoch(s) done, {sum(done)}/{M} stopped early or finished"

    step = 0
    while not all(done) and step < total:
        per_model = update()
        running += per_model.detach()
        step += 1
        bar.update(1)
        tick(step, where)
        ends = [m for m in range(M) if not done[m] and step % steps_per_epoch[m] == 0]
        if not ends:
            continue
        with torch.no_grad():
            scores = holdout()
        stopping = next(iter(scores.values()))
        for m in ends:
            epoch[m] += 1
            train = float(running[m]) / steps_per_epoch[m]
            running[m] = 0.0
            logs[m].update({"epochs": epoch[m], f"train_{names.key}": train})
            if writers is not None:
                writers[m].add_scalar(names.train_tag, train, epoch[m])
            h = float(stopping[m]) if has_holdout[m] else None
            if h is not None and writers is not None:
                for tag, values in scores.items():
                    writers[m].add_scalar(tag, float(values[m]), epoch[m])
            if stopper.update(net, m, epoch[m], h):
                logs[m].update({"best_epoch": epoch[m], **({} if h is None else {f"best_holdout_{names.key}": h})})
        loss = {"loss": f"{float(per_model.detach().mean()):.4f}"} if show_loss else {}
        bar.set_postfix(epoch=max(epoch), **loss, done=f"{sum(done)}/{M}", refresh=False)
    bar.close()
    stopper.restore(net)
    return logs
