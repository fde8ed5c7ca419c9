"""Several one-model policies of one kind as one policy of M models (model m = policy m).

The closed-loop simulator (:mod:`carfollow.sim.chain`) evaluates the vehicles of every stacked
group in one ``act`` call per step instead of one call per driver: a traffic mix of 20
calibrated IDM drivers costs one IDM evaluation a step, not 20. Each kind says how its policies
stack (:attr:`~carfollow.models.registry.ModelKind.stack`); :func:`stack` returns None when the
policies cannot be stacked (different kinds, shapes or settings, or a kind that declares no
stacking); they are then evaluated one by one. Elementwise policies (IDM, Loess grids) give the
same values stacked or not; networks may differ in the last float bits (a batched matrix
product's rounding depends on its shape).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..sim.simulator import Policy
from .registry import kind_of_policy


def stack_mlps(nets):
    """One :class:`~carfollow.models.nets.BatchedMLP` of ``len(nets)`` models from nets of one
    model each and one shape, or None."""
    from .nets import BatchedMLP, generators

    shapes = {tuple((k, tuple(v.shape)) for k, v in n.state_dict().items()) for n in nets}
    if len(shapes) != 1 or nets[0].n_models != 1:
        return None
    w1 = nets[0].hidden.weight
    out = BatchedMLP(len(nets), w1.shape[1], w1.shape[2], nets[0].out.weight.shape[2],
                     generators([0] * len(nets)))  # weights overwritten below
    out.load_state_dict({k: torch.cat([n.state_dict()[k] for n in nets]) for k in nets[0].state_dict()})
    return out.requires_grad_(False)


def stack(policies: Sequence[Policy]) -> Policy | None:
    """One policy whose model m is ``policies[m]`` (each holding one model), or None."""
    first = policies[0]
    if len(policies) < 2 or any(type(p) is not type(first) for p in policies):
        return None
    kind = kind_of_policy(first)
    if kind is None or kind.stack is None:
        return None
    return kind.stack(list(policies))
