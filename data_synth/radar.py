"""Radar logs of an instrumented car driving on expressways, at 10 Hz.

Each *lane* is one trip of one driver: a stream of traffic whose speed follows a regime process
(free flow, dense, congested, stop-and-go waves), a physical leader that tracks the stream with
its own offset, lag and noise, and the ego car driven by :class:`data_synth.driver.DriverBank`.
The radar reports the primary target in front: its id, longitudinal distance (the net gap),
lateral offset and relative speed, plus the ego's speed and acceleration, like the SHRP2 DAS the
paper's data came from.

Leader changes (each a new radar target id):

* **cut-in** (when the gap exceeds 12 m): a car from the next lane slots in at 40-75% of the
  current gap, 0-2.5 m/s faster than the ego; its lateral offset starts at 2.6-3.4 m and ramps
  to 0 over 1.5-3 s (so the filter's lateral test removes the first moments);
* **leader lane change**: the leader drifts out (lateral offset ramps to 3.6 m over 2-4 s)
  and the vehicle ahead of it, 5-40 m farther, becomes the target;
* **ego lane change**: a new leader in the new lane at a gap drawn around the current one
  (log-normal, sd 0.4, at least 4 m);
* **radar re-identification**: the tracker drops the target and picks it up under a new id
  (same vehicle, same kinematics), as automotive radars do;
* the target is **lost beyond the radar range** (150 m) and reacquired under a new id;
* a leader more than 250 m ahead is replaced by a slower car 100-150 m ahead (the ego catches up).

Curves and leader weaving appear as lateral excursions of 1.5-3.5 m lasting 4-8 s; otherwise
the target's lateral offset wanders (Ornstein-Uhlenbeck, sd 0.25 m).

The stream speed follows a schedule of regime episodes (exponential lengths, mean 45 s): free
flow, dense and congested traffic (stream speed Ornstein-Uhlenbeck around 19, 11 and 5.8 m/s,
scaled per driver) and stop-and-go waves (``A max(0, sin(phase) + c) / (1 + c)``, peak 6-11 m/s,
period 40-90 s, with stops where the sine is below ``-c``). The regime of each next episode is
drawn so that every driver's time shares track its weights (stratified exposure). A leader aims
at the stream speed plus its own offset (rate-limited to -0.8/+0.6 m/s^2), with a first-order lag
of 2.5-5 s, an Ornstein-Uhlenbeck acceleration noise (sd 0.4 m/s^2, 6 s) and acceleration in
[-3, 2] m/s^2.
The ego kinematics are the paper's Eq. 3: ``v(t+1) = v + a dt`` and
``S(t+1) = S + (dv(t) + dv(t+1)) / 2 dt``, so spacing is exactly the trapezoid integral of the
relative speed while the target id stays the same; the step is the package's
:func:`carfollow.sim.simulator.kinematic_step` (no second copy of the kinematics).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from carfollow.sim.simulator import kinematic_step

from .driver import DT, DriverBank, DriverParams

LOG_COLUMNS = ("time", "target_id", "long_dist", "lat_dist", "rel_speed", "own_speed", "own_acc")


@dataclass(frozen=True)
class TrafficParams:
    """The leader / traffic process (shared by every driver)."""

    regime_means: tuple[float, float, float] = (19.0, 11.0, 5.8)  # free, dense, congested stream speed, m/s
    regime_weights: tuple[float, float, float] = (0.2, 0.32, 0.26)  # stop-and-go weight is per driver
    regime_duration: float = 45.0  # s, mean time in a regime
    stream_sd: float = 1.8          # m/s, OU sd of the stream speed around the regime mean
    stream_tau: float = 25.0        # s
    sg_amplitude: tuple[float, float] = (6.0, 11.0)  # m/s, stop-and-go wave peak speed
    sg_shift: tuple[float, float] = (0.25, 0.8)     # sin shift: larger = shorter stops
    sg_period: tuple[float, float] = (40.0, 90.0)    # s
    leader_offset_sd: float = 1.0   # m/s, a leader's own speed offset from the stream
    leader_lag: tuple[float, float] = (2.5, 5.0)  # s, leader speed-control time constant
    leader_noise_sd: float = 0.4    # m/s^2, OU acceleration noise of the leader
    leader_noise_tau: float = 6.0   # s
    leader_acc: tuple[float, float] = (-3.0, 2.0)  # m/s^2
    wave_acc: tuple[float, float] = (-0.8, 0.6)  # m/s^2, fastest change of the speed a leader aims at
    new_leader_speed_sd: float = 1.2  # m/s, speed of a new leader (lane changes) around the old one's
    cutin_speed: tuple[float, float] = (0.0, 2.5)  # m/s, cut-in speed relative to the ego
    rate_reid: float = 1 / 14.0     # 1/s, radar re-identification
    rate_cutin: float = 1 / 80.0    # 1/s
    rate_leader_lc: float = 1 / 80.0  # 1/s
    rate_ego_lc: float = 1 / 200.0  # 1/s
    rate_curve: float = 1 / 300.0   # 1/s
    lat_sd: float = 0.25            # m, lateral wander of a target
    lat_tau: float = 5.0            # s
    radar_range: float = 150.0      # m
    far_gap: float = 250.0          # m


class _Lanes:
    """State of L trips, advanced together."""

    def __init__(self, drivers: list[DriverParams], tp: TrafficParams, rng: np.random.Generator, dt: float,
                 seconds: float):
        self.tp, self.rng, self.dt = tp, rng, dt
        L = self.L = len(drivers)
        self.speed_factor = np.array([d.traffic_speed_factor for d in drivers])
        w = np.array([list(tp.regime_weights) + [d.stop_go_share] for d in drivers])
        self.regime_p = w / w.sum(axis=1, keepdims=True)
        self._schedule(seconds)
        self.t = 0.0
        self.ep = np.zeros(L, dtype=int)
        self.regime = self.sched_regime[:, 0].copy()
        self.stream = np.zeros(L)
        self.stream = self._regime_mean()
        self.sg_amp = rng.uniform(*tp.sg_amplitude, L)
        self.sg_shift = rng.uniform(*tp.sg_shift, L)
        self.sg_period = rng.uniform(*tp.sg_period, L)
        self.sg_phase = rng.uniform(0, 2 * np.pi, L)
        self.off = rng.normal(0, tp.leader_offset_sd, L)
        self.lag = rng.uniform(*tp.leader_lag, L)
        self.eps_l = np.zeros(L)
        self.tgt = self._target()
        self.vl = self.tgt.copy()
        self.v = self.vl.copy()
        th = np.array([d.theta for d in drivers])
        s0 = np.array([d.s0 for d in drivers])
        self.S = s0 + 1.5 * th * self.v + rng.uniform(0, 5, L)
        self.next_id = np.ones(L, dtype=np.int64)
        self.tid = np.zeros(L, dtype=np.int64)
        self.lat_base = rng.normal(0, tp.lat_sd, L)
        self.lat_mode = np.zeros(L, dtype=int)  # 0 normal, 1 cut-in ramp in, 2 drifting out, 3 curve
        self.lat_t = np.zeros(L)   # time into the manoeuvre
        self.lat_T = np.ones(L)    # manoeuvre duration
        self.lat_A = np.zeros(L)   # manoeuvre amplitude (signed)
        self.lost = np.zeros(L, bool)

    # --- traffic ---------------------------------------------------------------------------
    def _schedule(self, seconds: float) -> None:
        """Per trip, a sequence of regime episodes whose time shares track the driver's mix.

        Episode lengths are exponential (mean ``regime_duration``, within [10 s, 4x mean]); each
        next regime is drawn with probability proportional to how far its share lags behind the
        driver's weight (stratified exposure: every driver meets nearly the same mix of traffic,
        in a random order).
        """
        rng, mean = self.rng, self.tp.regime_duration
        ends, regs = [], []
        for lane in range(self.L):
            w = self.regime_p[lane]
            elapsed, acc, e_l, r_l = 0.0, np.zeros(4), [], []
            while elapsed < seconds:
                d = float(np.clip(rng.exponential(mean), 10.0, 4 * mean))
                deficit = np.maximum(w * (elapsed + d) - acc, 0.0) + 0.02 * w
                r = int(rng.choice(4, p=deficit / deficit.sum()))
                acc[r] += d
                elapsed += d
                e_l.append(elapsed)
                r_l.append(r)
            ends.append(e_l)
            regs.append(r_l)
        E = max(len(e) for e in ends) + 1
        self.sched_end = np.full((self.L, E), np.inf)
        self.sched_regime = np.zeros((self.L, E), dtype=int)
        for lane, (e_l, r_l) in enumerate(zip(ends, regs)):
            self.sched_end[lane, :len(e_l)] = e_l
            self.sched_regime[lane, :len(r_l)] = r_l
            self.sched_regime[lane, len(r_l):] = r_l[-1]

    def _regime_mean(self):
        means = np.array(self.tp.regime_means + (0.0,))
        return means[np.minimum(self.regime, 3)] * self.speed_factor

    def _target(self):
        sg = self.sg_amp * np.maximum(0.0, np.sin(self.sg_phase) + self.sg_shift) / (1 + self.sg_shift)
        base = np.where(self.regime == 3, sg * self.speed_factor, self.stream)
        scale = np.where(self.regime == 3, 0.3, 1.0)  # leaders in a wave move together
        return np.maximum(base + scale * self.off, 0.0)

    def _new_id(self, mask):
        self.tid = np.where(mask, self.next_id, self.tid)
        self.next_id = self.next_id + mask

    def _replace_leader(self, mask, S_new, vl_new):
        self.S = np.where(mask, S_new, self.S)
        self.vl = np.where(mask, np.maximum(vl_new, 0.0), self.vl)
        self.off = np.where(mask, self.rng.normal(0, self.tp.leader_offset_sd, self.L), self.off)
        self.lag = np.where(mask, self.rng.uniform(*self.tp.leader_lag, self.L), self.lag)
        self.eps_l = np.where(mask, 0.0, self.eps_l)
        self._new_id(mask)

    def lateral(self):
        x = np.clip(self.lat_t / self.lat_T, 0.0, 1.0)
        ramp_in = self.lat_A * (1 - x)          # from A to 0
        ramp_out = self.lat_A * x               # from 0 to A
        bump = self.lat_A * np.sin(np.pi * x)   # 0 -> A -> 0
        extra = np.select([self.lat_mode == 1, self.lat_mode == 2, self.lat_mode == 3],
                          [ramp_in, ramp_out, bump], 0.0)
        return self.lat_base + extra

    def advance(self, a, u, z):
        """Advance one step with ego acceleration ``a``; ``u`` uniforms (5, L), ``z`` normals (3, L)."""
        tp, dt, rng, L = self.tp, self.dt, self.rng, self.L
        # stream speed
        self.t += dt
        switch = self.t >= self.sched_end[np.arange(L), self.ep]
        if switch.any():
            old = self.regime
            self.ep = self.ep + switch
            self.regime = self.sched_regime[np.arange(L), self.ep]
            entering_sg = switch & (self.regime == 3) & (old != 3)
            self.sg_amp = np.where(entering_sg, rng.uniform(*tp.sg_amplitude, L), self.sg_amp)
            self.sg_shift = np.where(entering_sg, rng.uniform(*tp.sg_shift, L), self.sg_shift)
            self.sg_period = np.where(entering_sg, rng.uniform(*tp.sg_period, L), self.sg_period)
        mean = self._regime_mean()
        self.stream += (mean - self.stream) * dt / tp.stream_tau + tp.stream_sd * np.sqrt(2 * dt / tp.stream_tau) * z[0]
        self.stream = np.maximum(self.stream, 0.0)
        self.sg_phase += 2 * np.pi * dt / self.sg_period
        # leader
        self.tgt += np.clip(self._target() - self.tgt, tp.wave_acc[0] * dt, tp.wave_acc[1] * dt)
        target = self.tgt
        self.eps_l += -self.eps_l * dt / tp.leader_noise_tau + tp.leader_noise_sd * np.sqrt(2 * dt / tp.leader_noise_tau) * z[1]
        stopped_wish = (target < 0.2) & (self.vl < 0.3)
        a_l = np.clip((target - self.vl) / self.lag + np.where(stopped_wish, 0.0, self.eps_l), *tp.leader_acc)
        vl_new = np.maximum(self.vl + a_l * dt, 0.0)
        vl_new = np.where(stopped_wish & (target < 0.05), np.maximum(self.vl - 1.0 * dt, 0.0), vl_new)
        # ego: the package's one Eq. 3 step (float64, the same operations as numpy's, so the same bits)
        v_new, _, S_new = kinematic_step(*(torch.from_numpy(x) for x in (self.v, self.vl - self.v, self.S, vl_new,
                                                                           np.asarray(a, dtype=float))), dt=dt)
        self.S = S_new.numpy()
        self.v, self.vl = v_new.numpy(), vl_new

        # lateral motion of the target
        self.lat_base += -self.lat_base * dt / tp.lat_tau + tp.lat_sd * np.sqrt(2 * dt / tp.lat_tau) * z[2]
        self.lat_t += dt
        done = (self.lat_mode > 0) & (self.lat_t >= self.lat_T)
        gone = done & (self.lat_mode == 2)
        self.lat_mode = np.where(done, 0, self.lat_mode)

        # events (each a new target id); at most one per lane per step
        free = self.lat_mode == 0
        ev = np.zeros(L, bool)
        # the drifting-out leader is gone: the car ahead of it becomes the target
        if gone.any():
            self._replace_leader(gone, self.S + rng.uniform(5, 40, L), self.vl + rng.normal(0, tp.new_leader_speed_sd, L))
            self.lat_base = np.where(gone, rng.normal(0, tp.lat_sd, L), self.lat_base)
            ev |= gone
        cutin = free & ~ev & (u[0] < tp.rate_cutin * dt) & (self.S > 12) & (self.v > 2)
        if cutin.any():
            self._replace_leader(cutin, self.S * rng.uniform(0.4, 0.75, L), self.v + rng.uniform(*tp.cutin_speed, L))
            self.lat_mode = np.where(cutin, 1, self.lat_mode)
            self.lat_t = np.where(cutin, 0.0, self.lat_t)
            self.lat_T = np.where(cutin, rng.uniform(1.5, 3.0, L), self.lat_T)
            self.lat_A = np.where(cutin, rng.choice([-1.0, 1.0], L) * rng.uniform(2.6, 3.4, L), self.lat_A)
            self.lat_base = np.where(cutin, 0.0, self.lat_base)
            ev |= cutin
        lc = free & ~ev & (u[1] < tp.rate_leader_lc * dt)
        if lc.any():
            self.lat_mode = np.where(lc, 2, self.lat_mode)
            self.lat_t = np.where(lc, 0.0, self.lat_t)
            self.lat_T = np.where(lc, rng.uniform(2.0, 4.0, L), self.lat_T)
            self.lat_A = np.where(lc, rng.choice([-1.0, 1.0], L) * 3.6, self.lat_A)
        ego = free & ~ev & ~lc & (u[2] < tp.rate_ego_lc * dt)
        if ego.any():
            self._replace_leader(ego, np.maximum(self.S * np.exp(rng.normal(0, 0.4, L)), 4.0),
                                 self.vl + rng.normal(0, tp.new_leader_speed_sd, L))
            ev |= ego
        curve = free & ~ev & ~lc & (u[3] < tp.rate_curve * dt)
        if curve.any():
            self.lat_mode = np.where(curve, 3, self.lat_mode)
            self.lat_t = np.where(curve, 0.0, self.lat_t)
            self.lat_T = np.where(curve, rng.uniform(4.0, 8.0, L), self.lat_T)
            self.lat_A = np.where(curve, rng.choice([-1.0, 1.0], L) * rng.uniform(1.5, 3.5, L), self.lat_A)
        reid = ~ev & (u[4] < tp.rate_reid * dt)
        if reid.any():
            self._new_id(reid)
            ev |= reid
        far = self.S > tp.far_gap
        if far.any():
            self._replace_leader(far, rng.uniform(100, 150, L), np.minimum(self.stream, self.v) * rng.uniform(0.8, 1.0, L))
            ev |= far
        # radar range: lost beyond it, a new id when it comes back
        out = self.S > tp.radar_range
        back = self.lost & ~out & ~ev
        if back.any():
            self._new_id(back)
        self.lost = out


def simulate_logs(drivers: list[DriverParams], seconds: float, rng: np.random.Generator,
                  traffic: TrafficParams | None = None, warmup: float = 60.0, dt: float = DT,
                  block: int = 1000, on_block=None) -> list[pd.DataFrame]:
    """One radar log per entry of ``drivers`` (repeat a driver for several trips).

    Each log is a DataFrame with :data:`LOG_COLUMNS` plus ``driver``; ``target_id`` is -1 and the
    target columns NaN when the radar has no target in range. ``on_block(fraction_done)`` is
    called after every ``block`` steps (progress reporting).
    """
    tp = traffic or TrafficParams()
    L = len(drivers)
    lanes = _Lanes(drivers, tp, rng, dt, seconds + warmup)
    bank = DriverBank(drivers, rng, dt)
    bank.reset(lanes.S, lanes.v, lanes.vl - lanes.v)
    n_warm = round(warmup / dt)
    n = round(seconds / dt)
    total = n_warm + n
    rec = {k: np.empty((n, L)) for k in ("long_dist", "lat_dist", "rel_speed", "own_speed", "own_acc")}
    rec_id = np.empty((n, L), dtype=np.int64)
    rec_lost = np.empty((n, L), dtype=bool)
    for b0 in range(0, total, block):
        m = min(block, total - b0)
        U = rng.random((m, 5, L))
        Z = rng.standard_normal((m, 5, L))
        for j in range(m):
            k = b0 + j
            a = bank.step(lanes.S, lanes.v, lanes.vl - lanes.v, Z[j, :2])
            i = k - n_warm
            if i >= 0:
                rec["long_dist"][i] = lanes.S
                rec["lat_dist"][i] = lanes.lateral()
                rec["rel_speed"][i] = lanes.vl - lanes.v
                rec["own_speed"][i] = lanes.v
                rec["own_acc"][i] = a
                rec_id[i] = lanes.tid
                rec_lost[i] = lanes.lost
            lanes.advance(a, U[j], Z[j, 2:])
        if on_block is not None:
            on_block((b0 + m) / total)
    t = np.arange(n) * dt
    logs = []
    for lane, d in enumerate(drivers):
        lost = rec_lost[:, lane]
        frame = pd.DataFrame({
            "time": t,
            "target_id": np.where(lost, -1, rec_id[:, lane]),
            **{k: np.where(lost & (k in ("long_dist", "lat_dist", "rel_speed")), np.nan, rec[k][:, lane])
               for k in ("long_dist", "lat_dist", "rel_speed", "own_speed", "own_acc")},
        })
        # the realised acceleration, so that v(t+1) = v(t) + a(t) dt holds to the last bit
        frame["own_acc"] = _realised_acc(frame["own_speed"].to_numpy(), frame["own_acc"].to_numpy(), dt)
        frame["driver"] = d.driver
        logs.append(frame)
    return logs


def _realised_acc(v: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
    out = a.copy()
    out[:-1] = np.diff(v) / dt
    return out
