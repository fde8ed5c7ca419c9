"""The synthetic human driver: a Gipps-type safe-speed model with human imperfections.

Deliberately *not* the Intelligent Driver Model (nor a neural net, Loess or DDPG policy, the
models the package calibrates). The decision rule combines Gipps' (1981) free-road acceleration
and safe-speed braking law with a Wiedemann-type approaching regime, and wraps it in the
perceptual and motor imperfections of real drivers:

* a reaction delay ``tau_r`` (0.5-1.5 s, driver-specific): the driver sees the gap and the
  leader's motion as they were ``tau_r`` seconds ago (a ring buffer) and extrapolates the gap
  over the delay with what it perceives (anticipation, as in Treiber's Human Driver Model); its
  own speed it feels without delay;
* perception thresholds (Wiedemann-type): a relative speed smaller than
  ``dv_thr_min + dv_thr_gap * gap`` is not perceived (taken as 0), and the pedal only moves when
  the wished acceleration departs from the current command by more than ``da_thr`` ("action
  points"), or when the wish is to brake harder than 1.5 m/s^2;
* a multiplicative, slowly drifting gap-estimation error (Ornstein-Uhlenbeck in log gap, sd
  ``sigma_gap``, correlation time 20 s) and an additive Ornstein-Uhlenbeck acceleration error
  (sd ``sigma_acc``, correlation time 1.5 s);
* a first-order pedal lag ``tau_p`` between command and realised acceleration;
* a short-latency (0.3 s) emergency reflex on the true state: time to collision below 1.2 s, or
  a gap below 1 m while closing, brakes at up to 4 m/s^2.

Equations (SI units, dt = 0.1 s). With perceived gap ``g``, own speed ``v``, perceived leader
speed ``vl`` and perceived relative speed ``dv`` (0 below the threshold):

    a_free  = 2.5 a_max (1 - v/V0) sqrt(0.025 + v/V0)                               (Gipps)
    v_safe  = -b theta + sqrt(b^2 theta^2 + b (2 (g - s0) - v theta + vl^2 / b))      (Gipps)
    a_safe  = (v_safe - v) / (theta if v_safe < v else t_relax)
    g_des   = s0 + 1.5 theta v               (Gipps' equilibrium gap)
    beyond g_des (approaching regime, Wiedemann-type):
    a_coast = max((vl + (g - g_des) / t_close - v) / 1.5 s, -0.3)   (stop accelerating)
    a_kin   = -1.6 max(-dv, 0)^2 / (2 (g - g_des))                  (match speeds at g_des)
    a*      = clip(min(a_free, a_safe, a_coast, a_kin), -4, a_max)

At equilibrium (v = vl) the gap is ``s0 + 1.5 theta v``: ``theta`` sets the time gap and ``s0``
the standstill gap; both differ by style. All arrays are vectorised over *lanes* (independent
trips, several per driver), so one time loop advances every trip at once. Randomness comes
only from the ``numpy`` Generator passed in.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

DT = 0.1
STYLES = ("aggressive", "conservative")

#: Per-style (mean, sd) of every driver parameter; drivers are drawn from a normal around the
#: mean truncated at ``TRUNCATE_SD`` sd, then clipped to ``BOUNDS``. Units: s, m, m/s, m/s^2.
STYLE_PARAMS: dict[str, dict[str, tuple[float, float]]] = {
    "aggressive": {
        "tau_r": (0.9, 0.15),        # reaction delay, s
        "theta": (0.66, 0.045),       # Gipps safety time (equilibrium time gap / 1.5), s
        "s0": (2.0, 0.3),            # standstill gap, m
        "a_max": (1.9, 0.2),         # maximum acceleration, m/s^2
        "b": (3.0, 0.25),            # braking the driver is willing to use, m/s^2
        "V0": (29.0, 1.5),           # desired speed, m/s
        "dv_thr_min": (0.5, 0.08),  # smallest perceivable relative speed, m/s
        "dv_thr_gap": (0.02, 0.005),  # growth of that threshold with gap, (m/s)/m
        "da_thr": (0.2, 0.04),      # action-point threshold on the acceleration command, m/s^2
        "sigma_gap": (0.06, 0.015),  # sd of the log gap-estimation error
        "sigma_acc": (0.07, 0.015),   # sd of the OU acceleration error, m/s^2
        "tau_p": (0.35, 0.05),       # pedal lag, s
        "t_close": (4.0, 0.7),       # approaching regime: excess gap closed at (excess / t_close), s
        "t_relax": (2.6, 0.25),      # relaxation time towards the safe speed, s
    },
    "conservative": {
        "tau_r": (1.2, 0.15),
        "theta": (0.98, 0.05),
        "s0": (3.2, 0.35),
        "a_max": (1.4, 0.15),
        "b": (2.5, 0.2),
        "V0": (25.0, 1.5),
        "dv_thr_min": (0.6, 0.08),
        "dv_thr_gap": (0.026, 0.005),
        "da_thr": (0.22, 0.04),
        "sigma_gap": (0.06, 0.015),
        "sigma_acc": (0.06, 0.015),
        "tau_p": (0.4, 0.05),
        "t_close": (6.0, 1.0),
        "t_relax": (3.25, 0.3),
    },
}

BOUNDS: dict[str, tuple[float, float]] = {
    "tau_r": (0.5, 1.5), "theta": (0.45, 1.6), "s0": (1.0, 5.0), "a_max": (0.8, 3.0),
    "b": (1.5, 4.0), "V0": (18.0, 36.0), "dv_thr_min": (0.05, 1.0), "dv_thr_gap": (0.0, 0.06),
    "da_thr": (0.02, 0.4), "sigma_gap": (0.0, 0.15), "sigma_acc": (0.02, 0.3), "tau_p": (0.15, 0.8),
    "t_close": (2.0, 15.0), "t_relax": (0.8, 5.0),
}

#: Traffic exposure per style, (mean, sd): aggressive drivers' trips run in slightly faster
#: traffic (the paper's Table 1: 10.50 vs 9.20 m/s), everyone meets ~6.5% (weight) stop-and-go.
EXPOSURE: dict[str, dict[str, tuple[float, float]]] = {
    "traffic_speed_factor": {"aggressive": (1.06, 0.015), "conservative": (0.94, 0.015)},
    "stop_go_share": {"aggressive": (0.065, 0.012), "conservative": (0.065, 0.012)},
}

#: Driver parameters are normal around the style's mean, truncated at this many sd.
TRUNCATE_SD = 1.5

#: Fixed (not driver-specific) constants of the model.
TAU_GAP = 20.0      # s, correlation time of the gap-estimation error
TAU_ACC = 1.5       # s, correlation time of the acceleration error
B_MAX = 4.0         # m/s^2, hardest braking used outside emergencies
B_EMERGENCY = 4.0   # m/s^2, reflex braking when the true time-to-collision becomes critical
TTC_REFLEX = 1.2    # s, time to collision below which the (0.3 s) reflex brakes
GAP_REFLEX = 1.0    # m, gap below which the reflex brakes when closing
REFLEX_DELAY = 0.3  # s
T_RELAX = 1.5       # s, relaxation time of the approaching regime
COAST_DECEL = 0.3   # m/s^2, deceleration of coasting (foot off the pedal)
APPROACH_MARGIN = 1.6  # braking on approach is this much stronger than the kinematic minimum
ANTICIPATION = 1.0  # fraction of the delay over which the perceived gap is extrapolated


@dataclass
class DriverParams:
    driver: str
    style: str
    tau_r: float
    theta: float
    s0: float
    a_max: float
    b: float
    V0: float
    dv_thr_min: float
    dv_thr_gap: float
    da_thr: float
    sigma_gap: float
    sigma_acc: float
    tau_p: float
    t_close: float
    t_relax: float
    # exposure, not behaviour: the traffic this driver's trips meet
    traffic_speed_factor: float = 1.0  # scales the stream speeds
    stop_go_share: float = 0.08        # weight of the stop-and-go regime

    def as_dict(self) -> dict:
        return asdict(self)


PARAM_NAMES = tuple(f.name for f in fields(DriverParams) if f.name not in ("driver", "style"))


def draw_driver(rng: np.random.Generator, driver: str, style: str, spread: float = 1.0) -> DriverParams:
    """One driver's parameters: normal around the style's means (sd scaled by ``spread``), clipped."""
    if style not in STYLE_PARAMS:
        raise ValueError(f"unknown style {style!r}; expected one of {STYLES}")
    values = {}
    for name, (mean, sd) in STYLE_PARAMS[style].items():
        lo, hi = BOUNDS[name]
        z = float(np.clip(rng.standard_normal(), -TRUNCATE_SD, TRUNCATE_SD))
        values[name] = float(np.clip(mean + z * sd * spread, lo, hi))
    mean, sd = EXPOSURE["traffic_speed_factor"][style]
    values["traffic_speed_factor"] = float(np.clip(rng.normal(mean, sd), 0.85, 1.15))
    mean, sd = EXPOSURE["stop_go_share"][style]
    values["stop_go_share"] = float(np.clip(rng.normal(mean, sd), 0.03, 0.2))
    return DriverParams(driver=driver, style=style, **values)


class DriverBank:
    """The human driver model for L lanes at once (one parameter set per lane)."""

    def __init__(self, params: list[DriverParams], rng: np.random.Generator, dt: float = DT,
                 reaction_delay: bool = True):
        """``reaction_delay=False``: the same law acting on the current state (no ``tau_r`` delay,
        no anticipation over it; the 0.3 s reflex latency stays), the memoryless reference rows of
        the report (:mod:`data_synth.policy`). The generator always uses the delayed law."""
        self.dt = dt
        self.rng = rng
        self.L = len(params)
        for name in PARAM_NAMES:
            setattr(self, name, np.array([getattr(p, name) for p in params], dtype=float))
        self.delay = np.clip(np.round(self.tau_r / dt).astype(int), 1, None)
        if not reaction_delay:
            self.tau_r = np.zeros(self.L)
            self.delay = np.zeros(self.L, dtype=int)
        self.reflex_delay = max(1, round(REFLEX_DELAY / dt))
        self.B = max(int(self.delay.max()), self.reflex_delay) + 2
        self.buf = None  # (B, 3, L) ring buffer of (gap, v, dv)
        self.k = 0
        self.lanes = np.arange(self.L)
        self.a_cmd = np.zeros(self.L)
        self.a_app = np.zeros(self.L)
        self.eps_acc = np.zeros(self.L)
        self.eta_gap = np.zeros(self.L)

    def reset(self, gap: np.ndarray, v: np.ndarray, dv: np.ndarray) -> None:
        self.buf = np.empty((self.B, 3, self.L))
        self.buf[:, 0] = gap
        self.buf[:, 1] = v
        self.buf[:, 2] = dv
        self.k = 0
        self.eta_gap = self.rng.normal(0.0, 1.0, self.L) * self.sigma_gap
        self.eps_acc = self.rng.normal(0.0, 1.0, self.L) * self.sigma_acc
        self.a_cmd = np.zeros(self.L)
        self.a_app = np.zeros(self.L)

    def desired(self, gap: np.ndarray, v: np.ndarray, vl: np.ndarray, dv: np.ndarray | None = None) -> np.ndarray:
        """The wished acceleration: min(Gipps free-road, Gipps safe-speed, approaching), clipped.

        ``gap``, ``v``, ``vl`` and ``dv`` are the perceived gap, own speed, leader speed and
        relative speed (``vl - v`` when ``dv`` is not given).
        """
        r = np.clip(v / self.V0, 0.0, 1.5)
        a_free = 2.5 * self.a_max * (1.0 - r) * np.sqrt(0.025 + r)
        b, th = self.b, self.theta
        disc = b * b * th * th + b * (2.0 * (gap - self.s0) - v * th + vl * vl / b)
        v_safe = -b * th + np.sqrt(np.maximum(disc, 0.0))
        # speeding up towards the safe speed is lazy (t_relax); slowing down to it is prompt (theta)
        a_safe = (v_safe - v) / np.where(v_safe < v, th, self.t_relax)
        # approaching regime (Wiedemann-type), beyond the desired gap g_des:
        # - stop accelerating (coast) once the closing speed exceeds excess gap / t_close;
        # - brake with the constant deceleration that matches the leader's speed at g_des
        #   (times APPROACH_MARGIN), so that slower leaders are approached smoothly
        g_des = self.s0 + 1.5 * th * v
        excess = gap - g_des
        far = excess > 0
        a_coast = np.where(far, np.maximum((vl + excess / self.t_close - v) / T_RELAX, -COAST_DECEL), np.inf)
        closing = np.maximum(-(vl - v if dv is None else dv), 0.0)
        a_kin = np.where(far & (closing > 0), -APPROACH_MARGIN * closing ** 2 / (2 * np.maximum(excess, 0.5)), np.inf)
        a = np.minimum(np.minimum(a_free, a_safe), np.minimum(a_coast, a_kin))
        return np.clip(a, -B_MAX, self.a_max)

    def step(self, gap: np.ndarray, v: np.ndarray, dv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Push the true state of this step, return the acceleration applied over the next step.

        ``z`` holds 2 standard normals per lane (gap error, acceleration error). The returned
        acceleration keeps the speed non-negative.
        """
        dt = self.dt
        B = self.B
        self.buf[self.k % B, 0] = gap
        self.buf[self.k % B, 1] = v
        self.buf[self.k % B, 2] = dv
        idx = (self.k - self.delay) % B
        g_d = self.buf[idx, 0, self.lanes]
        v_d = self.buf[idx, 1, self.lanes]
        dv_d = self.buf[idx, 2, self.lanes]
        self.k += 1

        # slowly drifting estimation error of the gap (log-normal, OU in log space)
        self.eta_gap += -self.eta_gap * dt / TAU_GAP + self.sigma_gap * np.sqrt(2 * dt / TAU_GAP) * z[0]
        thr = self.dv_thr_min + self.dv_thr_gap * g_d
        dv_hat = np.where(np.abs(dv_d) > thr, dv_d, 0.0)
        vl_hat = np.maximum(v_d + dv_hat, 0.0)
        # anticipation: the old view of the gap is extrapolated over the delay with the perceived
        # leader speed and the (felt, current) own speed
        g_hat = g_d * np.exp(self.eta_gap) + (vl_hat - v) * self.tau_r * ANTICIPATION
        g_hat = np.maximum(g_hat, 0.1)
        a_star = self.desired(g_hat, v, vl_hat, dv_hat)

        # action points: the pedal moves only when the wish departs enough (or when braking hard)
        update = (np.abs(a_star - self.a_cmd) > self.da_thr) | (a_star < -1.5)
        self.a_cmd = np.where(update, a_star, self.a_cmd)
        self.a_app += (self.a_cmd - self.a_app) * np.minimum(1.0, dt / self.tau_p)

        self.eps_acc += -self.eps_acc * dt / TAU_ACC + self.sigma_acc * np.sqrt(2 * dt / TAU_ACC) * z[1]
        a = self.a_app + self.eps_acc

        # reflex: a short-latency emergency brake on the (0.3 s old) true state
        ridx = (self.k - 1 - self.reflex_delay) % B
        g_r = self.buf[ridx, 0]
        closing = -self.buf[ridx, 2]
        ttc = np.where(closing > 0.05, g_r / np.maximum(closing, 1e-9), np.inf)
        reflex = (ttc < TTC_REFLEX) | ((g_r < GAP_REFLEX) & (closing > 0))
        if reflex.any():
            a = np.where(reflex, np.minimum(a, -B_EMERGENCY * np.clip(1.5 - ttc / TTC_REFLEX, 0.3, 1.0)), a)
            self.a_cmd = np.where(reflex, np.minimum(self.a_cmd, a), self.a_cmd)

        # at standstill with no wish to move, the car stays put (no creeping from noise)
        hold = (v < 0.05) & (self.a_cmd <= 0.05)
        a = np.where(hold, -v / dt, a)
        return np.maximum(a, -v / dt)
