"""The batched Eq. 3 simulator (open and closed loop) and the metrics every model is judged by."""

from .chain import ChainRollout, Drivers, simulate_platoon, simulate_ring
from .metrics import evaluate, pooled_rmspe, summarize
from .simulator import STATE_FEATURES, Policy, Rollout, kinematic_step, simulate

__all__ = ["STATE_FEATURES", "ChainRollout", "Drivers", "simulate_platoon", "simulate_ring", "Policy", "Rollout", "evaluate", "kinematic_step", "pooled_rmspe", "simulate", "summarize"]
