"""The reference policy: zero acceleration (the follower keeps its initial speed).

Not in the paper; it is the floor any learnt model must beat, and the yardstick issue-level
checks use ("validation speed RMSPE below a zero-acceleration policy").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .checkpoint import save_checkpoint
from .registry import FitTask, ModelKind, register


@dataclass
class ZeroConfig:
    kind: str = "zero"
    """Model kind (fixed)."""
    name: str = "zero"
    """Label used in reports and output folders."""


class ZeroPolicy:
    history = 1

    def initial_memory(self, batch_shape, like):
        return None

    def act(self, states: torch.Tensor, memory):
        return torch.zeros(states.shape[:-2], dtype=states.dtype, device=states.device), None


def fit(task: FitTask):
    done, todo = task.pending()  # a kind reuses only its own checkpoints (task.pending checks whose they are)
    return {**done, **{d: save_checkpoint(task.checkpoint_path(d), "zero", {}, task.config_yaml, owner=task.owner(d))
                       for d in todo}}


KIND = register(ModelKind("zero", ZeroConfig, fit, lambda payload: ZeroPolicy(), uses_seed=False,
                          labels={"zero": "Zero acc."}, policy=ZeroPolicy, reference="zero_acceleration"))
