"""Several one-model policies of one kind as one policy of M models (model m = policy m).

The closed-loop simulator (:mod:`carfollow.sim.chain`) evaluates the vehicles of every stacked
group in one ``act`` call per step instead of one call per driver: a traffic mix of 20
calibrated IDM drivers costs one IDM evaluation a step, not 20. :func:`stack` returns None when
the policies cannot be stacked (different kinds, shapes or settings); they are then evaluated
one by one. Elementwise policies (IDM, Loess grids) give the same values stacked or not; networks
may differ in the last float bits (a batched matrix product's rounding depends on its shape).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..sim.simulator import Policy


def _stack_mlp(nets):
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
    from .ddpg.networks import DDPGPolicy
    from .idm import IDMPolicy
    from .loess import GridPolicy
    from .nets import generators
    from .nna import MLPPolicy
    from .rnn import RNNNet, RNNPolicy

    first = policies[0]
    if len(policies) < 2 or any(type(p) is not type(first) for p in policies):
        return None
    if isinstance(first, IDMPolicy):
        if len({(p.min_spacing, p.max_deceleration, p.n_models) for p in policies}) != 1 or first.n_models != 1:
            return None
        return IDMPolicy(torch.cat([p.params for p in policies]), first.min_spacing, first.max_deceleration)
    if isinstance(first, MLPPolicy):
        if len({(p.history, p.bound) for p in policies}) != 1:
            return None
        net = _stack_mlp([p.net for p in policies])
        return None if net is None else MLPPolicy(net, first.history, first.bound)
    if isinstance(first, DDPGPolicy):
        if len({(p.history, p.max_acc, p.state_scale) for p in policies}) != 1:
            return None
        net = _stack_mlp([p.actor for p in policies])
        return None if net is None else DDPGPolicy(net, first.history, first.max_acc, first.state_scale)
    if isinstance(first, RNNPolicy):
        nets = [p.net for p in policies]
        if len({p.bound for p in policies}) != 1 or len({n.hidden for n in nets}) != 1 or nets[0].n_models != 1:
            return None
        net = RNNNet(len(nets), nets[0].hidden, generators([0] * len(nets)))  # weights overwritten below
        net.load_state_dict({k: torch.cat([n.state_dict()[k] for n in nets]) for k in nets[0].state_dict()})
        return RNNPolicy(net.requires_grad_(False), first.bound)
    if isinstance(first, GridPolicy):
        if len({tuple(p.values.shape) for p in policies}) != 1 or first.n_models != 1:
            return None
        return GridPolicy(torch.cat([p.values for p in policies]), torch.cat([p.lower for p in policies]),
                          torch.cat([p.upper for p in policies]))
    return None
