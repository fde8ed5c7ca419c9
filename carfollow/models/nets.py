"""Small neural networks batched over independent models.

A population of M networks with the same shape is stored as stacked weights ``(M, in, out)``
and evaluated with one batched matrix product, so that K DDPG agents, or one network per
driver, cost one call instead of K. Each model's slice is initialised from its own generator,
which makes a model's weights independent of how many others share the batch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

#: Fixed input scales for (speed m/s, relative speed m/s, spacing m): the paper feeds raw
#: states; dividing by typical magnitudes keeps ReLU units alive (docs/deviations.md).
STATE_SCALE = (10.0, 1.0, 20.0)


def generators(seeds: Sequence[int]) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


class BatchedLinear(nn.Module):
    """``y = x W + b`` for M models at once: ``x`` (M, N, in) -> (M, N, out)."""

    def __init__(self, n_models: int, n_in: int, n_out: int, gens: Sequence[torch.Generator] | None = None,
                 init_bound: float | None = None):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n_models, n_in, n_out))
        self.bias = nn.Parameter(torch.empty(n_models, 1, n_out))
        # nn.Linear's default: U(-1/sqrt(in), 1/sqrt(in)) for weight and bias; or a given bound
        # (DDPG initialises the last layers in a small range, Lillicrap et al. 2016).
        bound = init_bound if init_bound is not None else 1.0 / math.sqrt(n_in)
        with torch.no_grad():
            for m in range(n_models):
                g = gens[m] if gens is not None else None
                self.weight[m].uniform_(-bound, bound, generator=g)
                self.bias[m].uniform_(-bound, bound, generator=g)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedMLP(nn.Module):
    """One hidden ReLU layer (the paper's networks): in -> hidden -> out, for M models."""

    def __init__(self, n_models: int, n_in: int, n_hidden: int, n_out: int,
                 gens: Sequence[torch.Generator] | None = None, out_init: float | None = None):
        super().__init__()
        self.hidden = BatchedLinear(n_models, n_in, n_hidden, gens)
        self.out = BatchedLinear(n_models, n_hidden, n_out, gens, init_bound=out_init)

    @property
    def n_models(self) -> int:
        return self.hidden.weight.shape[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.hidden(x)))

    def select(self, index: Sequence[int]) -> BatchedMLP:
        """A copy holding only the models in ``index`` (e.g. one agent out of K)."""
        idx = torch.as_tensor(list(index), dtype=torch.long)
        clone = BatchedMLP.__new__(BatchedMLP)
        nn.Module.__init__(clone)
        clone.hidden = _select_linear(self.hidden, idx)
        clone.out = _select_linear(self.out, idx)
        return clone


def _select_linear(layer: BatchedLinear, idx: torch.Tensor) -> BatchedLinear:
    new = BatchedLinear.__new__(BatchedLinear)
    nn.Module.__init__(new)
    idx = idx.to(layer.weight.device)
    new.weight = nn.Parameter(layer.weight.detach()[idx].clone())
    new.bias = nn.Parameter(layer.bias.detach()[idx].clone())
    return new


_SCALES: dict[tuple, torch.Tensor] = {}


def scale_states(states: torch.Tensor, scale: Sequence[float] = STATE_SCALE) -> torch.Tensor:
    """Divide the last (feature) axis of ``(..., 3)`` states by the fixed scales."""
    # one scale tensor per device and dtype, made once: on a GPU a fresh one would be a
    # host-to-device copy on every environment step
    key = (states.device, states.dtype, tuple(float(s) for s in scale))
    divisor = _SCALES.get(key)
    if divisor is None:
        divisor = _SCALES[key] = states.new_tensor(key[2])
    return states / divisor


def restore_rows(net: nn.Module, kept: Sequence[list[torch.Tensor] | None]) -> None:
    """Put model ``m``'s parameters back to ``kept[m]`` (one tensor per parameter, its slice), where
    given: early stopping per model in a batch that trained on after some had stopped."""
    with torch.no_grad():
        for m, state in enumerate(kept):
            if state is not None:
                for p, value in zip(net.parameters(), state):
                    p[m] = value


class KeepBest:
    """Per-model early stopping for M networks trained as one batch: keeps each model's parameters
    of its best hold-out epoch (or of its last epoch when it has no hold-out)."""

    def __init__(self, n_models: int, patience: int, max_epochs: int):
        self.best = [math.inf] * n_models
        self.stale = [0] * n_models
        self.state: list[list[torch.Tensor] | None] = [None] * n_models
        self.done = [False] * n_models
        self.patience, self.max_epochs = patience, max_epochs

    def update(self, net: nn.Module, m: int, epoch: int, holdout: float | None) -> bool:
        """Record model ``m``'s finished ``epoch``; True when it became the kept one."""
        if holdout is not None:
            kept = holdout < self.best[m]
            if kept:
                self.best[m], self.stale[m] = holdout, 0
            else:
                self.stale[m] += 1
            self.done[m] = self.stale[m] >= self.patience or epoch >= self.max_epochs
        else:
            self.done[m] = kept = epoch >= self.max_epochs
        if kept:
            self.state[m] = [p.detach()[m].clone() for p in net.parameters()]
        return kept

    def restore(self, net: nn.Module) -> None:
        """Every model back to its kept epoch (later updates only kept the batch company)."""
        restore_rows(net, self.state)
