"""The batched Eq. 3 simulator and the metrics every model is judged by.

The closed loop (platoons, rings) is :mod:`carfollow.sim.chain`, imported from there: it stacks
policies of every kind (:mod:`carfollow.models.stacking`), and re-exporting it here would put every
kind's code in the import closure, hence the code fingerprint (:mod:`carfollow.fingerprint`), of
every job that simulates.
"""

from .metrics import evaluate, pooled_rmspe, summarize
from .simulator import STATE_FEATURES, Policy, Rollout, kinematic_step, simulate

__all__ = ["STATE_FEATURES", "Policy", "Rollout", "evaluate", "kinematic_step", "pooled_rmspe", "simulate", "summarize"]
