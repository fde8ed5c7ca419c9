"""A model kind from outside the package, as a user's own package would add one: a linear
car-following law ``acc = w . (rel_speed, spacing, speed, 1)`` fitted by ridge regression to the
observed accelerations. It reaches the package only through the ``carfollow.models`` entry point
group (tests/test_toy_kind.py writes the entry point), and ships its model config as a ConfigStore
node (``configs``), so no package file names it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from carfollow.models import FitTask, ModelKind, save_checkpoint
from carfollow.models.registry import register


@dataclass
class ToyConfig:
    kind: str = "toy"
    """Model kind (fixed)."""
    name: str = "toy"
    """Label used in output folders."""
    ridge: float = 1e-3
    """Ridge penalty of the least-squares fit."""
    bound: float = 3.0
    """Accelerations are clipped to +- this (m/s^2)."""


class ToyPolicy:
    history = 1

    def __init__(self, weights: torch.Tensor, bound: float):
        self.weights, self.bound = weights, float(bound)  # (M, 4)

    @property
    def n_models(self) -> int:
        return self.weights.shape[0]

    def initial_memory(self, batch_shape, like):
        return None

    def act(self, states: torch.Tensor, memory):
        s = states[..., -1, :]  # (M, P, 3): speed, rel_speed, spacing
        w = self.weights.to(s.dtype).unsqueeze(1)
        acc = w[..., 0] * s[..., 1] + w[..., 1] * s[..., 2] + w[..., 2] * s[..., 0] + w[..., 3]
        return acc.clamp(-self.bound, self.bound), None


def fit_weights(periods, ridge: float) -> np.ndarray:
    x, y = [], []
    for p in periods:
        acc = np.diff(p.v_follower) / 0.1
        x.append(np.stack([p.v_leader[:-1] - p.v_follower[:-1], p.spacing[:-1], p.v_follower[:-1],
                           np.ones(len(acc))], axis=1))
        y.append(acc)
    x, y = np.concatenate(x), np.concatenate(y)
    return np.linalg.solve(x.T @ x + ridge * np.eye(4), x.T @ y)


def fit(task: FitTask):
    done, todo = task.pending()
    for d in todo:
        w = fit_weights(task.calibration_periods([d])[0], task.model.ridge)
        done[d] = save_checkpoint(task.checkpoint_path(d), "toy", {"weights": torch.tensor(w).reshape(1, 4),
                                  "bound": task.model.bound}, task.config_yaml, owner=task.owner(d))
    return done


def load(payload: dict) -> ToyPolicy:
    return ToyPolicy(payload["state"]["weights"], float(payload["state"]["bound"]))


def stack(policies: list[ToyPolicy]) -> ToyPolicy | None:
    if len({p.bound for p in policies}) != 1:
        return None
    return ToyPolicy(torch.cat([p.weights for p in policies]), policies[0].bound)


def gains(checkpoints: dict[str, str]) -> dict[str, list[float]]:
    """The kind's extra result: each driver's fitted weights."""
    from carfollow.models import load_checkpoint

    return {d: load_checkpoint(p)["state"]["weights"].reshape(-1).tolist() for d, p in checkpoints.items()}


KIND = register(ModelKind("toy", ToyConfig, fit, load, required=("state.weights", "state.bound"), uses_seed=False,
                          labels={"toy": "Toy linear"}, policy=ToyPolicy, stack=stack,
                          extra_results={"gains": "tests.toy_kind:gains"}, configs={"toy": {}}))
