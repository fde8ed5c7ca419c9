"""DDPG's model-selection table (the DDPG kind's ``extra_results``): for each selection rule the
validation error of the episode it picks, read from the training history each policy
checkpoint keeps (every rule is tracked in the same run)."""

from __future__ import annotations

import numpy as np

from ..models import load_checkpoint
from .uncertainty import mean_ci


def selection_rules(checkpoints: dict[str, str]) -> dict[str, dict]:
    """For each DDPG model-selection rule, the validation error of the episode it picks per driver
    (``drivers``: {driver: {episode, spacing_rmspe, speed_rmspe}}) and its mean over drivers (read
    from the training history in each policy checkpoint: every rule is tracked in the same run)."""
    per_rule: dict[str, dict[str, dict]] = {}
    kept_rule = None
    for driver, path in checkpoints.items():
        payload = load_checkpoint(path)
        history, sel = payload["history"], payload["selection"]
        kept_rule = sel["rule"]
        for rule, ep in sel["choices"].items():
            if ep and "validation" in history[ep - 1]:
                v = history[ep - 1]["validation"]
                per_rule.setdefault(rule, {})[driver] = {"episode": ep, "spacing_rmspe": v["spacing_rmspe"],
                                                         "speed_rmspe": v["speed_rmspe"]}
    out = {}
    for rule, rows in per_rule.items():
        out[rule] = {k: float(np.mean([r[k] for r in rows.values()])) for k in ("spacing_rmspe", "speed_rmspe", "episode")}
        out[rule]["kept"] = rule == kept_rule
        out[rule]["drivers"] = rows
        out[rule]["ci"] = {k: mean_ci([r[k] for r in rows.values()]) for k in ("spacing_rmspe", "speed_rmspe")}
    return out
