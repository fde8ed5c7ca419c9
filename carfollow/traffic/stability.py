"""String stability of a car-following model: does a platoon damp or amplify a leader's perturbation?

For each equilibrium speed ``v_e``, B platoons of ``n_vehicles`` followers, all driven by the
model, start at the model's equilibrium gap behind a leader at ``v_e``; after a warm-up the
leader makes a braking pulse or oscillates (:mod:`carfollow.sim.leaders`). One more platoon,
whose leader never leaves ``v_e``, is the reference: vehicle i's speed deviation is
``dv_i(t) = v_i(t) - v_i_ref(t)`` (so a model that drifts without a perturbation is not
mistaken for an unstable one). Per vehicle we take the L2 norm ``sqrt(sum dv^2 dt)`` and the
Linf norm ``max |dv|`` (pulse) or the steady amplitude ``sqrt(2) rms(dv)`` over the second half
of the run (sinusoid), and the ratio from vehicle i - 1 to i; the platoon's *growth* is the
geometric mean of those ratios from the leader to the last vehicle, ``(norm_N / norm_0)^(1/N)``.
Verdict: ``unstable`` when a growth exceeds ``1 + tolerance`` for any perturbation, or a vehicle
collides; else ``stable``. Formulas and sources: docs/traffic.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ..config import StringStabilityConfig
from ..data.dataset import DT
from ..sim import leaders
from ..sim.chain import Drivers, equilibrium_gap, simulate_platoon
from ..sim.simulator import Policy


def perturbations(cfg: StringStabilityConfig) -> list[str]:
    return ["pulse"] + [f"sine {p:g} s" for p in cfg.sine_periods]


def string_stability(policy: Policy, cfg: StringStabilityConfig, dt: float = DT, progress: bool = False,
                     desc: str = "string stability") -> list[dict]:
    """One dict per equilibrium speed: ``speed``, ``gap``, per perturbation the per-vehicle norms,
    ratios and growth, ``collisions`` and the ``verdict``."""
    return string_stability_many([policy], cfg, dt, progress, desc)[0]


def string_stability_many(policies: Sequence[Policy], cfg: StringStabilityConfig, dt: float = DT,
                          progress: bool = False, desc: str = "string stability") -> list[list[dict]]:
    """:func:`string_stability` of several models (e.g. every driver's) in one batched rollout:
    ``D x speeds x (1 + perturbations)`` platoons, platoon b driven by its model alone."""
    speeds = torch.as_tensor(cfg.speeds, dtype=torch.float64)
    names = perturbations(cfg)
    S, n_cases, D, N = len(speeds), 1 + len(names), len(policies), cfg.n_vehicles  # the reference first
    steps = int(round((cfg.warmup + cfg.duration) / dt)) + 1
    start = int(round(cfg.warmup / dt))
    rows = []
    for v in speeds.tolist():
        rows.append(leaders.constant(v, steps))
        rows.append(leaders.braking_pulse(v, steps, cfg.warmup, cfg.pulse_decel, cfg.pulse_seconds, dt))
        rows += [leaders.sinusoid(v, steps, cfg.sine_amplitude, p, cfg.warmup, dt) for p in cfg.sine_periods]
    lead = torch.cat(rows).repeat(D, 1)  # (D * S * n_cases, T)
    B = lead.shape[0]
    gaps = torch.stack([equilibrium_gap(p, speeds) for p in policies])  # (D, S)
    speed0 = speeds.repeat_interleave(n_cases).repeat(D).unsqueeze(1).expand(B, N).clone()
    spacing0 = gaps.repeat_interleave(n_cases, dim=1).reshape(B, 1).expand(B, N).clone()
    index = torch.arange(D).repeat_interleave(S * n_cases).unsqueeze(1).expand(B, N).clone()
    roll = simulate_platoon(Drivers(list(policies), index), lead, speed0, spacing0, dt=dt, progress=progress, desc=desc)
    speed = torch.cat([lead.unsqueeze(1), roll.speed], dim=1).view(D, S, n_cases, N + 1, steps)
    collided = roll.collided.view(D, S, n_cases, N)
    half = (steps - start) // 2
    out = []
    for m in range(D):
        per_speed = []
        for k, v in enumerate(speeds.tolist()):
            dev = (speed[m, k, 1:] - speed[m, k, :1])[..., start:]  # (perturbations, N + 1, T')
            res = {"speed": v, "gap": float(gaps[m, k]), "collisions": int(collided[m, k].sum()), "perturbations": {}}
            unstable = bool(collided[m, k].any())
            for j, name in enumerate(names):
                d = dev[j]
                l2 = torch.sqrt((d ** 2).sum(-1) * dt)
                peak = d.abs().amax(-1) if name == "pulse" else math.sqrt(2.0) * torch.sqrt((d[:, half:] ** 2).mean(-1))
                entry = {}
                for label, norm in (("l2", l2), ("linf" if name == "pulse" else "amplitude", peak)):
                    ratio = norm[1:] / norm[:-1].clamp_min(1e-300)
                    growth = float((norm[-1] / norm[0].clamp_min(1e-300)) ** (1.0 / N))
                    entry[label] = {"norms": norm.tolist(), "ratios": ratio.tolist(), "growth": growth,
                                    "max_ratio": float(ratio.max())}
                entry["growth"] = entry["l2" if name == "pulse" else "amplitude"]["growth"]
                unstable |= not (entry["growth"] <= 1.0 + cfg.tolerance)  # NaN (a diverged run) is unstable
                res["perturbations"][name] = entry
            res["verdict"] = "unstable" if unstable else "stable"
            per_speed.append(res)
        out.append(per_speed)
    return out


def idm_linear_criterion(params: Sequence[float], speed: float) -> dict:
    """IDM's linear string-stability criterion at equilibrium speed ``speed`` (docs/traffic.md).

    ``params`` are ``(v0, T, a_max, b_comf, beta, s0)`` (:data:`carfollow.models.idm.PARAM_NAMES`).
    With the package's ``dv = v_leader - v`` and the partial derivatives of the acceleration
    ``f(s, v, dv)`` at equilibrium, a platoon is linearly string stable iff
    ``f_v^2 / 2 - f_v f_dv - f_s >= 0`` (Treiber & Kesting 2013, ch. 15). Returns the
    derivatives, the equilibrium gap and the criterion (positive: stable).
    """
    v0, T, a, b, beta, s0 = (float(x) for x in params)
    free = 1.0 - (speed / v0) ** beta
    if free <= 0:
        raise ValueError(f"speed {speed} m/s is not below the desired speed v0={v0} m/s")
    s_star = s0 + speed * T
    s = s_star / math.sqrt(free)
    f_s = 2.0 * a * s_star ** 2 / s ** 3
    f_v = -a * (beta * speed ** (beta - 1.0) / v0 ** beta + 2.0 * s_star * T / s ** 2)
    f_dv = a * s_star * speed / (s ** 2 * math.sqrt(a * b))
    return {"gap": s, "f_s": f_s, "f_v": f_v, "f_dv": f_dv, "criterion": 0.5 * f_v ** 2 - f_v * f_dv - f_s}
