"""The IDM kind: the Intelligent Driver Model (:mod:`.idm_law`) calibrated by a GA
(:mod:`.calibrate_ga`). The law and its calibration are modules of their own so that the GA can
build on the law without the law knowing of the GA."""

from __future__ import annotations

import torch

from .calibrate_ga import fit_idm
from .idm_law import (
    LOWER,
    PARAM_NAMES,
    UPPER,
    IDMConfig,
    IDMPolicy,
    load,
    params_at_bounds,
    policy_from_config,
)
from .registry import FitTask, ModelKind, register


def fit(task: FitTask):
    return fit_idm(task)


def stack(policies: list[IDMPolicy]) -> IDMPolicy | None:
    first = policies[0]
    if len({(p.min_spacing, p.max_deceleration, p.n_models) for p in policies}) != 1 or first.n_models != 1:
        return None
    return IDMPolicy(torch.cat([p.params for p in policies]), first.min_spacing, first.max_deceleration)


KIND = register(ModelKind("idm", IDMConfig, fit, load,
                          required=("state.params", "state.min_spacing", "state.max_deceleration"),
                          labels={"idm": "IDM"}, models=("idm",), batched=False, policy=IDMPolicy, stack=stack))

__all__ = ["KIND", "LOWER", "PARAM_NAMES", "UPPER", "IDMConfig", "IDMPolicy", "fit", "load",
           "params_at_bounds", "policy_from_config", "stack"]
