"""String stability of a car-following model: does a platoon damp or amplify a leader's perturbation?

The verdict comes from a **frequency sweep** over the band where car-following instability lives
(periods ``band``, default 10-600 s, log-spaced): for each equilibrium speed ``v_e`` and period P,
one follower of the model starts at its equilibrium gap behind a leader at ``v_e``; after a warm-up
the leader oscillates, ``v_e - A sin(2 pi t / P)`` with a small A (0.01 m/s), and once the
transient has decayed (``settle``) the follower's speed deviation from an unperturbed twin is
projected on the leader's frequency over whole periods. The **gain** ``|G(P)|`` is the ratio of
that Fourier coefficient to the leader's: the amplitude ratio from one car to the next in a
homogeneous platoon, the transfer function of the (linearised) model. **Unstable** when the peak
gain over the band exceeds ``1 + tolerance`` or a vehicle collides (**unresponsive** when, without a
collision, the peak stays below :data:`UNRESPONSIVE_GAIN`: the follower ignores its leader); the
peak and its period are reported. Periods of one rollout share a length, so they are grouped by length and each group is
one batched rollout of every model, speed and period.

For every policy without recurrent memory, :func:`linear_transfer` also gives the exact transfer
function of the linearised discrete update (the policy's Jacobian over its window by central
differences, then the z-transform of Eq. 3): the check of the simulated sweep, and the exact peak
between its grid points. A **braking pulse** through a platoon of ``n_vehicles`` (L2 and Linf
growth per vehicle) is reported beside: a finite-amplitude, broadband perturbation.
Formulas, tolerances and sources: docs/traffic.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from ..config import StringStabilityConfig
from ..data.dataset import DT
from ..sim import leaders
from ..sim.chain import Drivers, equilibrium_gap, simulate_platoon
from ..sim.simulator import Policy

#: Periods whose run lengths differ by at most this factor share one rollout (the sweep's cost).
GROUP_RATIO = 2.6
#: Below this peak gain a collision-free model is ``unresponsive`` rather than stable.
UNRESPONSIVE_GAIN = 0.01
#: Points per decade of the dense grid on which the linearised transfer function is evaluated.
LINEAR_POINTS_PER_DECADE = 200


def band_periods(cfg: StringStabilityConfig, dt: float = DT) -> list[float]:
    """The sweep's periods: ``band_points`` log-spaced in ``band``, rounded to whole steps."""
    lo, hi = (float(x) for x in cfg.band)
    if not 0 < lo <= hi or cfg.band_points < 1:
        raise ValueError(f"string_stability.band must be [shortest, longest] > 0 with band_points >= 1, "
                         f"got {list(cfg.band)} and {cfg.band_points}")
    raw = np.geomspace(lo, hi, cfg.band_points) if cfg.band_points > 1 else np.array([lo])
    return sorted({round(float(p) / dt) * dt for p in raw})


def _run_seconds(cfg: StringStabilityConfig, period: float) -> float:
    return cfg.warmup + cfg.settle + cfg.cycles * period


def _groups(periods: list[float], cfg: StringStabilityConfig) -> list[list[float]]:
    out: list[list[float]] = []
    for p in periods:
        if out and _run_seconds(cfg, p) <= GROUP_RATIO * _run_seconds(cfg, out[-1][0]):
            out[-1].append(p)
        else:
            out.append([p])
    return out


def string_stability(policy: Policy, cfg: StringStabilityConfig, dt: float = DT, progress: bool = False,
                     desc: str = "string stability") -> list[dict]:
    """One dict per equilibrium speed (see :func:`string_stability_many`)."""
    return string_stability_many([policy], cfg, dt, progress, desc)[0]


def string_stability_many(policies: Sequence[Policy], cfg: StringStabilityConfig, dt: float = DT,
                          progress: bool = False, desc: str = "string stability") -> list[list[dict]]:
    """String stability of several models (e.g. every driver's) in batched rollouts.

    Per model, per equilibrium speed: ``speed``, ``gap``, ``sweep`` (``periods``, ``gains``,
    ``peak_gain``, ``peak_period``), ``linear`` (the linearised transfer function's ``peak_gain``,
    ``peak_period``, ``gains`` at the sweep's periods and ``max_difference`` from the sweep; None
    for recurrent policies), ``pulse`` (per-vehicle L2/Linf norms, ratios, growth),
    ``collisions`` and the ``verdict``.
    """
    speeds = [float(v) for v in cfg.speeds]
    periods = band_periods(cfg, dt)
    D, S = len(policies), len(speeds)
    gaps = torch.stack([equilibrium_gap(p, torch.tensor(speeds, dtype=torch.float64)) for p in policies])  # (D, S)
    sweep_gain = torch.empty(D, S, len(periods), dtype=torch.float64)
    sweep_collisions = torch.zeros(D, S, dtype=torch.long)
    col = 0
    groups = _groups(periods, cfg)
    for g, group in enumerate(groups):
        gains, crashed = _sweep(policies, speeds, gaps, group, cfg, dt, progress,
                                f"{desc} (sweep {g + 1}/{len(groups)})")
        sweep_gain[..., col:col + len(group)] = gains
        sweep_collisions += crashed
        col += len(group)
    pulse = _pulse(policies, speeds, gaps, cfg, dt, progress, f"{desc} (pulse)")
    out = []
    for m, policy in enumerate(policies):
        per_speed = []
        for k, v in enumerate(speeds):
            gains = sweep_gain[m, k]
            j = int(torch.nan_to_num(gains, nan=math.inf).argmax())
            peak = float(gains[j])
            lin = linear_transfer(policy, v, float(gaps[m, k]), periods, cfg.band, dt)
            if lin is not None:
                lin["max_difference"] = float(np.max(np.abs(np.asarray(lin["gains"]) - gains.numpy())))
            res = {"speed": v, "gap": float(gaps[m, k]),
                   "sweep": {"periods": periods, "gains": gains.tolist(), "peak_gain": peak, "peak_period": periods[j]},
                   "linear": lin, "pulse": pulse[m][k],
                   "collisions": int(sweep_collisions[m, k]) + pulse[m][k]["collisions"]}
            unstable = res["collisions"] > 0 or not (peak <= 1.0 + cfg.tolerance)  # NaN (a diverged run) is unstable
            # a follower whose speed does not follow the leader's at any period (saturated, stopped)
            # damps everything without being a car follower
            res["verdict"] = "unstable" if unstable else ("unresponsive" if peak < UNRESPONSIVE_GAIN else "stable")
            per_speed.append(res)
        out.append(per_speed)
    return out


def _sweep(policies, speeds, gaps, periods, cfg, dt, progress, desc):
    """Gains ``(D, S, len(periods))`` of one group of periods, and collisions ``(D, S)``."""
    D, S, n = len(policies), len(speeds), len(periods)
    seconds = max(_run_seconds(cfg, p) for p in periods)
    steps = int(round(seconds / dt)) + 1
    rows = []
    for v in speeds:  # the reference twin first, then one row per period
        rows.append(leaders.constant(v, steps))
        rows += [leaders.sinusoid(v, steps, cfg.sine_amplitude, p, cfg.warmup, dt) for p in periods]
    lead = torch.cat(rows).repeat(D, 1)  # (D * S * (1 + n), T)
    B = lead.shape[0]
    speed0 = torch.tensor(speeds, dtype=torch.float64).repeat_interleave(1 + n).repeat(D).unsqueeze(1)
    spacing0 = gaps.repeat_interleave(1 + n, dim=1).reshape(B, 1)
    index = torch.arange(D).repeat_interleave(S * (1 + n)).unsqueeze(1)
    roll = simulate_platoon(Drivers(list(policies), index), lead, speed0, spacing0.clone(), dt=dt, progress=progress,
                            desc=desc)
    lead_v = lead.view(D, S, 1 + n, steps)
    follow = roll.speed[:, 0].view(D, S, 1 + n, steps)
    t = torch.arange(steps, dtype=torch.float64) * dt - cfg.warmup
    gains = torch.empty(D, S, n, dtype=torch.float64)
    for j, p in enumerate(periods):
        cycles = int((t[-1] + dt - cfg.settle) // p + 1e-9)
        k = int(round(cycles * p / dt))  # whole periods, whole samples: the projection is exact for a sinusoid
        w = 2 * math.pi / p
        basis = torch.exp(torch.complex(torch.zeros(k, dtype=torch.float64), -w * t[-k:]))
        lead_c = ((lead_v[:, :, 1 + j, -k:] - lead_v[:, :, 0, -k:]) * basis).sum(-1)
        foll_c = ((follow[:, :, 1 + j, -k:] - follow[:, :, 0, -k:]) * basis).sum(-1)
        gains[..., j] = foll_c.abs() / lead_c.abs()
    crashed = roll.collided.view(D, S, 1 + n).sum(-1)
    return gains, crashed


def _pulse(policies, speeds, gaps, cfg, dt, progress, desc) -> list[list[dict]]:
    """The braking pulse through a platoon of ``n_vehicles``: per vehicle L2 and Linf norms of the
    speed deviation from the unperturbed twin, ratios and the growth ``(norm_N / norm_0)^(1/N)``."""
    D, S, N = len(policies), len(speeds), cfg.n_vehicles
    steps = int(round((cfg.warmup + cfg.duration) / dt)) + 1
    start = int(round(cfg.warmup / dt))
    rows = []
    for v in speeds:
        rows.append(leaders.constant(v, steps))
        rows.append(leaders.braking_pulse(v, steps, cfg.warmup, cfg.pulse_decel, cfg.pulse_seconds, dt))
    lead = torch.cat(rows).repeat(D, 1)  # (D * S * 2, T)
    B = lead.shape[0]
    speed0 = torch.tensor(speeds, dtype=torch.float64).repeat_interleave(2).repeat(D).unsqueeze(1).expand(B, N).clone()
    spacing0 = gaps.repeat_interleave(2, dim=1).reshape(B, 1).expand(B, N).clone()
    index = torch.arange(D).repeat_interleave(S * 2).unsqueeze(1).expand(B, N).clone()
    roll = simulate_platoon(Drivers(list(policies), index), lead, speed0, spacing0, dt=dt, progress=progress, desc=desc)
    speed = torch.cat([lead.unsqueeze(1), roll.speed], dim=1).view(D, S, 2, N + 1, steps)
    collided = roll.collided.view(D, S, 2, N)
    out = []
    for m in range(D):
        per = []
        for k in range(S):
            d = (speed[m, k, 1] - speed[m, k, 0])[..., start:]  # (N + 1, T')
            entry = {"collisions": int(collided[m, k].sum())}
            for label, norm in (("l2", torch.sqrt((d ** 2).sum(-1) * dt)), ("linf", d.abs().amax(-1))):
                ratio = norm[1:] / norm[:-1].clamp_min(1e-300)
                entry[label] = {"norms": norm.tolist(), "ratios": ratio.tolist(), "max_ratio": float(ratio.max()),
                                "growth": float((norm[-1] / norm[0].clamp_min(1e-300)) ** (1.0 / N))}
            entry["growth"] = entry["l2"]["growth"]
            per.append(entry)
        out.append(per)
    return out


def linear_transfer(policy: Policy, speed: float, gap: float, periods: Sequence[float],
                    band: Sequence[float] | None = None, dt: float = DT) -> dict | None:
    """The exact transfer function of the policy's linearised discrete update at ``(gap, speed)``.

    The Jacobian of the acceleration over the window, ``a_x,k = da / dx(t - k)`` for ``x`` in
    (speed, rel_speed, spacing) and lag ``k < history``, by central differences on a stationary
    window; then, with ``A_x(z) = sum_k a_x,k z^-k`` and ``Q(z) = dt (1 + z) / (2 (z - 1))`` (Eq. 3's
    trapezoidal gap update), the follower's speed over the leader's is
    ``G(z) = dt (A_dv + A_s Q) / (z - 1 - dt A_v + dt (A_dv + A_s Q))`` at ``z = exp(i 2 pi dt / P)``.
    Returns ``gains`` at ``periods``, and ``peak_gain`` / ``peak_period`` on a dense grid of ``band``
    (default the periods' range); None for a policy with recurrent memory (not a function of its window).
    """
    H = int(policy.history)
    like = torch.zeros(1, dtype=torch.float64)
    if policy.initial_memory((1, 1), like) is not None:
        return None
    def act_at(s: float, ds: float = 0.0) -> torch.Tensor:
        probe = torch.tensor([[speed, 0.0, s], [speed, 0.0, s + ds]], dtype=torch.float64)
        with torch.no_grad():
            return policy.act(probe.unsqueeze(1).expand(2, H, 3).unsqueeze(0).clone(), None)[0][0]

    h = 1e-4 if act_at(gap).dtype == torch.float64 else 1e-2  # float32 policies: rounding would dominate a smaller step
    # the grid-interpolated equilibrium gap refined by Newton steps on a(speed, 0, s) = 0, kept only
    # while |a| shrinks (a learned model need not have an exact equilibrium)
    for _ in range(4):
        a0, a1 = (float(x) for x in act_at(gap, h))
        slope = (a1 - a0) / h
        if not (slope > 0 and math.isfinite(a0)) or abs(a0) < 1e-15:
            break
        trial = gap - a0 / slope
        if not abs(float(act_at(trial)[0])) < abs(a0):
            break
        gap = trial
    base = torch.tensor([speed, 0.0, gap], dtype=torch.float64)
    windows = base.expand(2 * 3 * H, H, 3).clone()
    for k in range(H):  # lag k = window index H - 1 - k
        for c in range(3):
            r = 2 * (3 * k + c)
            windows[r, H - 1 - k, c] += h
            windows[r + 1, H - 1 - k, c] -= h
    with torch.no_grad():
        acc, _ = policy.act(windows.unsqueeze(0), None)
    acc = acc[0].double().numpy()
    jac = ((acc[0::2] - acc[1::2]) / (2 * h)).reshape(H, 3)  # (lag, channel)

    def gain(P: np.ndarray) -> np.ndarray:
        z = np.exp(1j * 2 * np.pi * dt / P)
        lags = z[:, None] ** -np.arange(H)[None, :]
        A_v, A_dv, A_s = (lags @ jac[:, c] for c in range(3))
        Q = dt * (1 + z) / (2 * (z - 1))
        num = dt * (A_dv + A_s * Q)
        return np.abs(num / (z - 1 - dt * A_v + num))

    lo, hi = (float(x) for x in (band if band is not None else (min(periods), max(periods))))
    dense = np.geomspace(lo, hi, max(2, int(LINEAR_POINTS_PER_DECADE * math.log10(hi / lo)) + 1))
    g = gain(dense)
    j = int(np.argmax(g))
    return {"gains": gain(np.asarray(periods, dtype=float)).tolist(), "peak_gain": float(g[j]),
            "peak_period": float(dense[j]), "jacobian": jac.tolist(), "step": h, "gap": gap}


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
