"""The Intelligent Driver Model (paper Eq. 1-2) as a batched policy: its parameters, bounds and config.

One :class:`IDMPolicy` holds M parameter sets ``(v0, T, a_max, b_comf, beta, s0)`` and acts on
``(M, P, 1, 3)`` states, so that a whole GA population is one simulator call. The calibration
itself (pymoo GA, paper section 5.3) lives in :mod:`carfollow.models.calibrate_ga`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..sim.simulator import Policy

#: Parameter order of every (M, 6) parameter tensor and of the bounds.
PARAM_NAMES = ("v0", "T", "a_max", "b_comf", "beta", "s0")
#: Bounds of the authors' later public calibration code (NOTES item 8).
LOWER = (1.0, 0.1, 0.1, 0.1, 1.0, 0.1)
UPPER = (41.7, 5.0, 5.0, 5.0, 10.0, 10.0)


@dataclass
class IDMConfig:
    kind: str = "idm"
    """Model kind (fixed)."""
    name: str = "idm"
    """Label used in reports and output folders."""
    lower: list[float] = field(default_factory=lambda: list(LOWER))
    """Lower bounds of the GA's search box for (v0 m/s, T s, a_max m/s^2, b_comf m/s^2, beta, s0 m):
    1, 0.1, 0.1, 0.1, 1, 0.1. Source: the bounds of the paper's authors' later public IDM
    calibration code (../shared/paper/NOTES.md item 8); the paper itself gives none."""
    upper: list[float] = field(default_factory=lambda: list(UPPER))
    """Upper bounds, same order and source: 41.7 (150 km/h), 5, 5, 5, 10, 10."""
    bound_margin: float = 0.01
    """A calibrated parameter within this fraction of its bound range (upper - lower) of either
    bound is reported (log warning, the checkpoint's and metrics.json's ``diagnostics``, the
    report): the GA pinned it there, so the data may want a value outside the box."""
    population: int = 300
    """GA population size (paper: 300)."""
    max_generations: int = 300
    """Most generations per run, the initial random population counting as generation 1 (paper: 300)."""
    stall_generations: int = 100
    """Stall window (paper: 100): after more than this many generations, a run stops once the
    weighted average relative change of its best fitness over the window is at most
    ``stall_tolerance`` (MATLAB ga's MaxStallGenerations test; formula in
    ``carfollow.models.calibrate_ga.stalled``)."""
    stall_tolerance: float = 1e-6
    """MATLAB ga's FunctionTolerance default."""
    runs: int = 12
    """Independent GA runs per driver; the best parameter set over all runs is kept (paper: 12)."""
    lockstep: int = 6
    """How many runs advance together, their populations evaluated together (more models per
    simulator call amortise its per-step overhead: 6 was 1.45x faster than 1 on a synthetic driver).
    Does not change any run's result (docs/baselines.md)."""
    crossover_prob: float = 0.9
    """SBX crossover probability (pymoo default)."""
    crossover_eta: float = 15.0
    """SBX distribution index (pymoo default)."""
    mutation_eta: float = 20.0
    """Polynomial-mutation distribution index (pymoo default; per-variable probability 1/6)."""
    collision_penalty: float = 1.0
    """Added to a parameter set's fitness per calibration period in which its simulated spacing
    reached 0 (1.0 = as bad as a 100% spacing RMSPE), so any collision-free set beats a colliding one
    of similar error."""
    min_spacing: float = 0.1
    """Guard: the spacing in Eq. 1's interaction term is clamped to at least this (m), so that the
    formula stays finite when the simulated spacing reaches 0 or below."""
    max_deceleration: float = 9.0
    """Guard: the acceleration is clamped to at least minus this (m/s^2, about the physical limit
    of braking); Eq. 1 never exceeds a_max, so no upper clamp is needed."""
    workers: int = 1
    """Processes the runs are spread over (1: in this process). Same results for any value; 2 on
    a 2-core machine halves the wall time when nothing else runs (docs/baselines.md)."""
    step_elements: int = 48_000
    """Most models x periods per simulator call (the size of each per-step tensor); larger batches
    are split evenly into calls below it. A few 10^4 keeps a step's tensors in the L2 cache."""
    bucket_overhead: float = 8.0
    """Periods are simulated in groups of similar length (padding to the longest of each group, not
    of all); a step's fixed cost counted as this many periods decides the grouping; negative: one
    group."""
    max_elements: int = 16_000_000
    """Memory cap of one simulator call: models x periods x steps (its trajectories are stored,
    16 bytes each: 256 MB at the cap)."""
    retain_memory: bool = True
    """Ask glibc (mallopt) to keep freed memory for reuse instead of returning it to the OS: each
    evaluation allocates up to ~250 MB of trajectories and temporaries, and re-faulting those pages
    cost ~15% of the calibration time. Process-wide and permanent; ignored where glibc is absent."""
    dtype: str = "float32"
    """Simulation precision during calibration (float32 or float64)."""


class IDMPolicy:
    """Eq. 1-2 for M parameter sets at once. ``params`` is ``(M, 6)`` in :data:`PARAM_NAMES` order.

    With the package's relative speed ``dv = v_leader - v`` (positive when the gap opens):

        s*(v, dv) = s0 + max(0, v T - v dv / (2 sqrt(a_max b_comf)))               (Eq. 2)
        a         = a_max [1 - (v / v0)^beta - (s* / max(S, min_spacing))^2]      (Eq. 1)

    then clamped below at ``-max_deceleration``.
    """

    history = 1
    models_innermost = True  # per-model (M, 1) parameter columns: see simulator.step_vehicles

    def __init__(self, params: torch.Tensor, min_spacing: float = 0.1, max_deceleration: float = 9.0):
        params = torch.as_tensor(params)
        if params.dim() != 2 or params.shape[1] != len(PARAM_NAMES):
            raise ValueError(f"IDM params must be (M, {len(PARAM_NAMES)}) {PARAM_NAMES}, got {tuple(params.shape)}")
        if not torch.isfinite(params).all() or (params <= 0).any():
            raise ValueError("IDM params must be finite and positive")
        self.params = params
        self.min_spacing = float(min_spacing)
        self.max_deceleration = float(max_deceleration)
        self._derived = None

    @property
    def n_models(self) -> int:
        return self.params.shape[0]

    def _coefficients(self, like: torch.Tensor):
        """Per-model columns ``(M, 1)`` in the states' dtype, with divisions and logs done once."""
        if self._derived is None or self._derived[0].dtype != like.dtype or self._derived[0].device != like.device:
            p = self.params.to(dtype=like.dtype, device=like.device)
            v0, T, a, b, beta, s0 = (p[:, i:i + 1].contiguous() for i in range(len(PARAM_NAMES)))
            self._derived = (a, T, s0, beta, -beta * torch.log(v0), 0.5 / torch.sqrt(a * b))
        return self._derived

    def initial_memory(self, batch_shape, like):
        if batch_shape[0] != self.n_models:
            raise ValueError(f"IDM policy holds {self.n_models} parameter sets but the simulator has M={batch_shape[0]}")

    def act(self, states: torch.Tensor, memory):
        # In-place ops on fresh temporaries: this runs ~10^6 times per GA calibration.
        a, T, s0, beta, minus_beta_log_v0, inv_2sqrt_ab = self._coefficients(states)
        v, dv, S = states[..., -1, :].unbind(-1)
        desired = torch.addcmul(T, dv, inv_2sqrt_ab, value=-1.0).mul_(v).clamp_min_(0.0).add_(s0)  # Eq. 2
        # (v / v0)^beta = exp(beta log v - beta log v0): 3x faster than pow with a tensor
        # exponent; v = 0 gives exp(-inf) = 0 exactly.
        terms = torch.addcmul(minus_beta_log_v0, beta, torch.log(v)).exp_()
        ratio = desired.div_(S.clamp_min(self.min_spacing))
        terms.addcmul_(ratio, ratio)  # + (s* / S)^2
        acc = torch.addcmul(a, a, terms, value=-1.0)  # Eq. 1
        return acc.clamp_min_(-self.max_deceleration), None


def params_at_bounds(params, lower, upper, margin: float = 0.01) -> list[dict]:
    """The parameters of one calibrated set within ``margin`` of their bound range of a bound:
    ``[{"param", "value", "bound": "lower"|"upper", "limit"}]``, in :data:`PARAM_NAMES` order."""
    out = []
    for name, x, lo, hi in zip(PARAM_NAMES, (float(v) for v in params), lower, upper):
        tol = margin * (float(hi) - float(lo))
        for side, limit in (("lower", float(lo)), ("upper", float(hi))):
            if abs(x - limit) <= tol:
                out.append({"param": name, "value": x, "bound": side, "limit": limit})
    return out


def policy_from_config(params: torch.Tensor, cfg: IDMConfig) -> IDMPolicy:
    return IDMPolicy(params, cfg.min_spacing, cfg.max_deceleration)


def load(payload: dict) -> Policy:
    state = payload["state"]
    return IDMPolicy(state["params"].reshape(1, len(PARAM_NAMES)), float(state["min_spacing"]),
                     float(state["max_deceleration"]))
