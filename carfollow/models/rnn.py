"""RNN car-following model (paper appendix C, after Zhou et al.), trained through the simulator.

    h_t = ReLU(W_h h_{t-1} + W_i I_t + b_i)        (C.1)
    O_t = W_o h_t + b_o                             (C.2)
    a_t = action_bound * tanh(O_t)                  (bounded like the other models; 0 = O_t as is)

``I_t`` is the current simulated (speed, relative speed, spacing), scaled by
:data:`carfollow.models.nets.STATE_SCALE`; the hidden state ``h`` is the policy's memory, reset to
zero at each period start. Training minimises Eq. C.3, the mean over every simulated sample of
the squared relative spacing error ``((S_sim - S_obs) / S_obs)^2``, by back-propagation through
whole simulated periods (``carfollow.sim.simulate(..., grad=True)``: the kinematics are in the
graph), with Adam on minibatches of periods.

All drivers of a task train at once as M independent RNNs; each driver's initial weights,
minibatch order come from its own generators (its hold-out slice is the run's selection slice), gradients are clipped per model
and Adam is element-wise, so a driver's model does not depend on its companions.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from ..data.dataset import Period, PeriodBatch
from ..sim.metrics import masked_mse, pooled_rmspe
from ..sim.simulator import simulate
from .batched_fit import LossNames, fit_batched, train_epochs
from .nets import BatchedLinear, generators, scale_states
from .nna import IndexStream
from .registry import FitTask, ModelKind, register

log = logging.getLogger(__name__)


@dataclass
class RNNConfig:
    kind: str = "rnn"
    """Model kind (fixed)."""
    name: str = "rnn"
    """Label used in reports and output folders."""
    hidden: int = 60
    """Hidden ReLU units (Zhou et al.: 60)."""
    action_bound: float = 3.0
    """Acceleration = this x tanh(O_t) (m/s^2), the other models' range; 0 uses Eq. C.2's linear
    output unbounded (the simulator still clamps the speed at 0)."""
    lr: float = 1e-3
    """Adam learning rate (paper silent)."""
    epochs: int = 100
    """Most passes over a driver's training periods."""
    batch_periods: int = 10
    """Periods simulated per update (0: all of a driver's training periods, one update per epoch)."""
    grad_clip: float = 1.0
    """Clip each model's gradient to this L2 norm before the Adam step (0: no clipping); long
    back-propagation through the spacing integrator can produce spikes."""
    patience: int = 20
    """Stop a driver after this many epochs without a lower hold-out loss; its best epoch is kept."""
    min_spacing_obs: float = 0.1
    """Floor (m) of the observed spacing in Eq. C.3's denominator, so a near-zero observed gap cannot
    dominate the loss."""


class RNNNet(nn.Module):
    """M independent Elman RNNs with stacked weights: in (M, 3, H) + b_i, W_h (M, H, H), out (M, H, 1)."""

    def __init__(self, n_models: int, hidden: int, gens: Sequence[torch.Generator] | None = None):
        super().__init__()
        self.inp = BatchedLinear(n_models, 3, hidden, gens)
        self.rec = nn.Parameter(torch.empty(n_models, hidden, hidden))
        bound = 1.0 / math.sqrt(hidden)  # nn.RNN's default U(-1/sqrt(H), 1/sqrt(H))
        with torch.no_grad():
            for m in range(n_models):
                self.rec[m].uniform_(-bound, bound, generator=gens[m] if gens is not None else None)
        self.out = BatchedLinear(n_models, hidden, 1, gens)

    @property
    def n_models(self) -> int:
        return self.rec.shape[0]

    @property
    def hidden(self) -> int:
        return self.rec.shape[1]

    def step(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x`` (M, P, 3) scaled inputs, ``h`` (M, P, H) -> (O_t (M, P), h_t)."""
        h = torch.relu(torch.baddbmm(self.inp(x), h, self.rec))  # C.1
        return self.out(h).squeeze(-1), h  # C.2

    def select(self, index: Sequence[int]) -> RNNNet:
        idx = torch.as_tensor(list(index), dtype=torch.long)
        clone = RNNNet(len(idx), self.hidden, generators([0] * len(idx)))  # weights overwritten below
        clone.load_state_dict({k: v.detach()[idx.to(v.device)].clone() for k, v in self.state_dict().items()})
        return clone


class RNNPolicy:
    history = 1

    def __init__(self, net: RNNNet, bound: float):
        self.net = net
        self.bound = float(bound)

    def initial_memory(self, batch_shape, like):
        M, P = batch_shape
        if M != self.net.n_models:
            raise ValueError(f"policy holds {self.net.n_models} RNNs but the simulator has M={M}")
        return torch.zeros(M, P, self.net.hidden, dtype=self.net.rec.dtype, device=like.device)

    def act(self, states: torch.Tensor, h: torch.Tensor):
        x = scale_states(states[..., -1, :].to(self.net.rec.dtype))
        out, h = self.net.step(x, h)
        acc = self.bound * torch.tanh(out) if self.bound > 0 else out
        return acc.to(states.dtype), h


def spacing_loss(roll, min_obs: float) -> torch.Tensor:
    """Eq. C.3 per model: the masked mean of ((S_sim - S_obs) / S_obs)^2, as a masked MSE of the ratio."""
    ratio = roll.spacing / roll.observed.spacing.clamp_min(min_obs)
    return masked_mse(ratio, torch.ones_like(ratio), roll.mask)


def select_rows(batch: PeriodBatch, idx: torch.Tensor) -> PeriodBatch:
    """Periods ``idx`` (M, k) of a stacked ``(M, P, T)`` batch, per model, cut to the longest of them
    (the simulation, and back-propagation, stop there)."""
    T = int(torch.gather(batch.lengths, 1, idx).max())

    def take(x):
        if x.dim() == 2:
            return torch.gather(x, 1, idx)
        return torch.gather(x[..., :T], 1, idx[..., None].expand(-1, -1, T))

    return PeriodBatch(*(take(getattr(batch, f)) for f in PeriodBatch._fields()))


def clip_per_model(params: Sequence[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scale each model's slice of the gradients to at most ``max_norm``; returns the norms (M,)."""
    grads = [p.grad for p in params if p.grad is not None]
    norms = torch.sqrt(sum(g.pow(2).flatten(1).sum(dim=1) for g in grads))
    if max_norm > 0:
        scale = (max_norm / (norms + 1e-12)).clamp(max=1.0)
        for g in grads:
            g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
    return norms


def train_rnns(groups: Sequence[Sequence[Period]], seeds: Sequence[int], cfg: RNNConfig, progress: bool = False,
               writers: Sequence | None = None, desc: str = "rnn",
               holdouts: Sequence[Sequence[Period]] | None = None,
               device: str | torch.device = "cpu") -> tuple[RNNNet, list[dict]]:
    """Fit one RNN per group of training periods, early-stopped on its ``holdouts`` group (the
    selection slice, :func:`carfollow.models.selection.selection_split`; an empty or missing group:
    exactly ``epochs`` epochs, the last kept); returns the M RNNs and per-model logs.
    ``device``: where the RNNs train and their periods are simulated (initial weights and
    minibatch order come from CPU generators whatever the device)."""
    dev = torch.device(device)
    if cfg.hidden < 1 or cfg.epochs < 1 or cfg.patience < 1 or cfg.batch_periods < 0:
        raise ValueError("rnn: hidden, epochs and patience must be at least 1, batch_periods at least 0")
    M = len(groups)
    fit_groups, hold_groups, streams, inits = [], [], [], []
    holdouts = holdouts if holdouts is not None else [[] for _ in groups]
    for periods, hold_p, seed in zip(groups, holdouts, seeds):
        fit_p, hold_p = list(periods), list(hold_p)
        fit_groups.append(fit_p)
        hold_groups.append(hold_p)
        streams.append(IndexStream(len(fit_p), torch.Generator().manual_seed(seed + 1)))
        inits.append(torch.Generator().manual_seed(seed))
    net = RNNNet(M, cfg.hidden, inits).to(dev)
    policy = RNNPolicy(net, cfg.action_bound)
    train = PeriodBatch.stack(fit_groups, dtype=torch.float32).to(device=dev)
    has_hold = [len(h) > 0 for h in hold_groups]
    hold = PeriodBatch.stack([h if h else g[:1] for h, g in zip(hold_groups, fit_groups)],
                             dtype=torch.float32).to(device=dev)
    # One minibatch size for all (a tensor shape): a driver with fewer periods repeats some in a batch.
    k = cfg.batch_periods or max(len(g) for g in fit_groups)
    steps_per_epoch = [math.ceil(len(g) / k) for g in fit_groups]
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)

    def update() -> torch.Tensor:
        idx = torch.stack([s.take(k) for s in streams]).to(dev)
        roll = simulate(policy, select_rows(train, idx), n_models=M, grad=True)
        per_model = spacing_loss(roll, cfg.min_spacing_obs)
        opt.zero_grad(set_to_none=True)
        per_model.sum().backward()
        clip_per_model(list(net.parameters()), cfg.grad_clip)
        opt.step()
        return per_model

    def holdout() -> dict[str, torch.Tensor]:
        hroll = simulate(policy, hold, n_models=M)
        return {"holdout/spacing_loss_C3": spacing_loss(hroll, cfg.min_spacing_obs),
                "holdout/spacing_rmspe": pooled_rmspe(hroll.spacing, hroll.observed.spacing, hroll.mask)}

    logs = train_epochs(net, steps_per_epoch, cfg.epochs, cfg.patience, update, holdout, has_hold,
                        LossNames("loss", "train/spacing_loss_C3"), writers, desc, progress, unit="update",
                        what="RNN(s)", logger=log, show_loss=True)
    return net, logs


def fit(task: FitTask):
    return fit_many([task])[0]


def fit_many(tasks: list[FitTask], state_dir=None):
    """Every task's drivers (several seeds' tasks: drivers x seeds) as one batch of networks."""
    cfg: RNNConfig = tasks[0].model

    def checkpoint_state(net, m: int) -> dict:
        return {"net": {k: v.detach().clone() for k, v in net.select([m]).state_dict().items()},
                "hidden": cfg.hidden, "action_bound": cfg.action_bound}

    return fit_batched(tasks, "rnn", train_rnns, checkpoint_state)


def load(payload: dict) -> RNNPolicy:
    state = payload["state"]
    net = RNNNet(1, int(state["hidden"]), generators([0]))  # weights overwritten below
    net.load_state_dict(state["net"])
    net.requires_grad_(False)
    return RNNPolicy(net, float(state["action_bound"]))


def stack(policies: list[RNNPolicy]) -> RNNPolicy | None:
    nets = [p.net for p in policies]
    if len({p.bound for p in policies}) != 1 or len({n.hidden for n in nets}) != 1 or nets[0].n_models != 1:
        return None
    net = RNNNet(len(nets), nets[0].hidden, generators([0] * len(nets)))  # weights overwritten below
    net.load_state_dict({k: torch.cat([n.state_dict()[k] for n in nets]) for k in nets[0].state_dict()})
    return RNNPolicy(net.requires_grad_(False), policies[0].bound)


KIND = register(ModelKind("rnn", RNNConfig, fit, load,
                          required=("state.net", "state.hidden", "state.action_bound"), fit_many=fit_many,
                          labels={"rnn": "RNN"}, models=("rnn",), policy=RNNPolicy, stack=stack))
