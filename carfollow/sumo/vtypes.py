"""Calibrated IDM drivers as SUMO vehicle types (``carFollowModel="IDM"``).

SUMO's IDM (``MSCFModel_IDM::_v``) computes, for a follower at speed ``v`` behind a leader at
speed ``vL`` with the bumper-to-bumper gap ``S``:

    s*  = minGap + max(0, v tau + v (v - vL) / (2 sqrt(accel decel)))
    acc = accel [1 - (v / v_des)^delta - (s* / max(S, 0.001))^2]
    v'  = max(0, v + acc dt / n) repeated n = max(1, round(dt / stepping)) times

which with ``n = 1`` (``stepping`` = the step length) is the package's Eq. 1-2 followed by the
first line of Eq. 3, term by term: ``v0 = v_des``, ``T = tau``, ``a_max = accel``, ``b_comf =
decel``, ``beta = delta``, ``s0 = minGap``. ``v_des`` is SUMO's desired speed on the lane,
``min(maxSpeed, desiredMaxSpeed * speedFactor, lane speed limit * speedFactor)``: the types here set
``desiredMaxSpeed = v0``, ``speedFactor = 1``, ``speedDev = 0`` (SUMO's default 0.1 would draw a
random desired speed per vehicle) and a ``maxSpeed`` cap far above ``v0`` (``maxSpeed`` also clamps
the speed itself, which the package never does). Braking harder than ``decel`` is SUMO's
"emergency braking", bounded by ``emergencyDecel``: set to the package's ``max_deceleration``
guard. ``collisionMinGapFactor = 0``: SUMO's IDM otherwise reports a collision once the gap falls
below half of ``minGap``, the package only at a gap of 0. The position update that makes the gap
follow Eq. 3's trapezoid is SUMO's ballistic one (:func:`sumo_options`). docs/sumo.md has the
table and the measured agreement.
"""

from __future__ import annotations

import math
import statistics
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from ..models.idm_law import PARAM_NAMES

#: package IDM parameter -> SUMO vType attribute (same SI units on both sides).
SUMO_ATTRIBUTE = {"v0": "desiredMaxSpeed", "T": "tau", "a_max": "accel", "b_comf": "decel",
                  "beta": "delta", "s0": "minGap"}
#: Default vehicle length (m, SUMO's passenger car). The package's spacing is the net gap, so the
#: length only places vehicles; it never enters the dynamics.
LENGTH = 5.0
#: Default ``maxSpeed`` (m/s): a cap far above any calibrated ``v0`` (GA upper bound 41.7 m/s).
SPEED_CAP = 70.0


def params_dict(params: Sequence[float] | torch.Tensor | Mapping[str, float]) -> dict[str, float]:
    """IDM parameters as ``{name: value}`` in :data:`PARAM_NAMES`, checked finite and positive."""
    if isinstance(params, Mapping):
        unknown = set(params) - set(PARAM_NAMES)
        missing = set(PARAM_NAMES) - set(params)
        if unknown or missing:
            raise ValueError(f"IDM parameters need exactly {PARAM_NAMES}; unknown {sorted(unknown)}, "
                             f"missing {sorted(missing)}")
        out = {k: float(params[k]) for k in PARAM_NAMES}
    else:
        values = torch.as_tensor(params, dtype=torch.float64).reshape(-1).tolist()
        if len(values) != len(PARAM_NAMES):
            raise ValueError(f"IDM parameters need {len(PARAM_NAMES)} values {PARAM_NAMES}, got {len(values)}")
        out = dict(zip(PARAM_NAMES, values))
    bad = [k for k, x in out.items() if not (math.isfinite(x) and x > 0)]
    if bad:
        raise ValueError(f"IDM parameters must be finite and positive: {', '.join(f'{k}={out[k]}' for k in bad)}")
    return out


def idm_vtype(type_id: str, params, step_length: float = 0.1, max_deceleration: float = 9.0,
              length: float = LENGTH, speed_cap: float = SPEED_CAP) -> dict[str, str]:
    """The attributes of one SUMO ``<vType>`` equal to the package's IDM with ``params``."""
    p = params_dict(params)
    if speed_cap <= p["v0"]:
        raise ValueError(f"speed_cap {speed_cap} m/s must exceed v0 = {p['v0']} m/s (it clamps the speed)")
    attrs = {"id": type_id, "carFollowModel": "IDM"}
    attrs.update({SUMO_ATTRIBUTE[k]: repr(v) for k, v in p.items()})
    attrs.update({
        "stepping": repr(float(step_length)),  # one IDM sub-step per simulation step (Eq. 3's Euler step)
        "emergencyDecel": repr(float(max(max_deceleration, p["b_comf"]))),
        "collisionMinGapFactor": "0",
        "maxSpeed": repr(float(speed_cap)),
        "speedFactor": "1", "speedDev": "0",
        "length": repr(float(length)),
    })
    return attrs


def write_vtypes(path: str | Path, vtypes: Mapping[str, object], step_length: float = 0.1,
                 max_deceleration: float = 9.0, length: float = LENGTH, speed_cap: float = SPEED_CAP) -> Path:
    """Write ``{type_id: IDM params}`` as a SUMO additional file of ``<vType>`` elements.

    Refuses to overwrite an existing file (a user's edited types are not lost).
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path}: exists; not overwriting it")
    root = ET.Element("additional")
    opts = sumo_options(step_length)  # "--" may not appear in an XML comment: the options without it
    root.append(ET.Comment(" carfollow IDM drivers; equal to its Eq. 1-3 when SUMO runs with the options "
                           + ", ".join(f"{k[2:]} {v}" for k, v in zip(opts[::2], opts[1::2])) + " "))
    for type_id, params in vtypes.items():
        ET.SubElement(root, "vType", idm_vtype(str(type_id), params, step_length, max_deceleration, length, speed_cap))
    ET.indent(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path


def sumo_options(step_length: float = 0.1) -> list[str]:
    """SUMO command-line options under which its IDM is the package's Eq. 1-3.

    ``--step-method.ballistic``: positions advance by the mean of the old and new speed times the
    step, so the gap follows ``S + (dv(t) + dv(t+1)) / 2 dt`` (SUMO's default Euler update uses the
    new speed only). The step must be a whole number of milliseconds (SUMO's time unit).
    """
    ms = float(step_length) * 1000.0
    if step_length <= 0 or abs(ms - round(ms)) > 1e-9:
        raise ValueError(f"step length {step_length} s must be a positive whole number of milliseconds")
    return ["--step-length", repr(float(step_length)), "--step-method.ballistic", "true"]


def checkpoint_params(path: str | Path) -> dict:
    """``{params: {name: value}, max_deceleration}`` of an IDM checkpoint."""
    from ..models.checkpoint import load_checkpoint

    payload = load_checkpoint(path)
    if payload["kind"] != "idm":
        raise ValueError(f"{path}: a {payload['kind']!r} checkpoint, not an IDM one")
    state = payload["state"]
    return {"params": params_dict(state["params"]), "max_deceleration": float(state["max_deceleration"])}


def archetype_params(driver_params: Mapping[str, Mapping[str, float]],
                     styles: Mapping[str, str]) -> dict[str, dict[str, float]]:
    """One parameter set per driving style: the per-parameter median over the style's drivers.

    The median (not the mean) because GA calibrations put some parameters of some drivers at a
    bound (a v0 of 41.7 m/s for a driver never free-flowing): one such driver moves a mean far,
    a median not. The result is a set no single driver need have; docs/sumo.md says so.
    """
    missing = sorted(set(driver_params) - set(styles))
    if missing:
        raise ValueError(f"no driving style for driver(s) {missing}")
    out: dict[str, dict[str, float]] = {}
    for style in sorted(set(styles[d] for d in driver_params)):
        members = [params_dict(driver_params[d]) for d in driver_params if styles[d] == style]
        out[style] = {k: statistics.median(p[k] for p in members) for k in PARAM_NAMES}
    return out
