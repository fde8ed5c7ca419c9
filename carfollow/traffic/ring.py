"""Stop-and-go waves on a ring road (Sugiyama et al. 2008): do they form, when, how strong, how fast.

From a :class:`~carfollow.sim.chain.ChainRollout` of rings (docs/traffic.md has the formulas):

* ``amplitude``: standard deviation of every vehicle's speed over the samples after the
  transient (pooled over vehicles and time), m/s;
* ``formed``: ``amplitude > threshold``; ``formed_at``: the first time the standard deviation of
  the speeds across the vehicles exceeds ``threshold`` (s, NaN if never);
* ``wave_speed``: the lag ``tau`` (up to ``max_lag``) that maximises the cross-correlation of the
  speed deviations of consecutive vehicles (i - 1 -> i, summed over the pairs, divided by the
  number of overlapping samples) gives ``c = v_mean - (L / N) / tau``
  (the wave reaches the vehicle ``L / N`` m behind ``tau`` s later, while it drove
  ``v_mean tau``), in km/h, negative upstream; NaN without waves;
* ``mean_speed``, ``density`` (veh/km) and ``flow = density x mean_speed`` (veh/h): a point of
  the fundamental diagram; ``collisions``: vehicles whose gap reached 0.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..sim.chain import ChainRollout

#: Sugiyama et al. (2008, New J. Phys. 10 033001): the jam on their 230 m circuit travelled
#: upstream at about 20 km/h; the report puts it beside the models' wave speed.
SUGIYAMA_WAVE_KMH = -20.0


def ring_measures(roll: ChainRollout, transient: float, threshold: float = 0.5, max_lag: float = 20.0) -> list[dict]:
    """One dict per ring of the rollout (see the module docstring)."""
    if roll.ring_length is None:
        raise ValueError("ring_measures needs a ring rollout (simulate_ring)")
    dt = roll.dt
    B, N, T = roll.speed.shape
    k0 = int(round(transient / dt))
    if not 0 <= k0 < T - 1:
        raise ValueError(f"transient {transient} s leaves no samples of a {T * dt:.0f} s run")
    speed = roll.speed.double()
    after = speed[..., k0:]
    across = speed.std(dim=1)  # (B, T): spread of speeds over the vehicles at each step
    out = []
    for b in range(B):
        L = float(roll.ring_length[b])
        amp = float(after[b].std())
        mean_speed = float(after[b].mean())
        above = (across[b] > threshold).nonzero(as_tuple=True)[0]
        formed = amp > threshold
        density = 1000.0 * N / L
        out.append({
            "length": L, "vehicles": N, "density": density, "mean_speed": mean_speed,
            "flow": density * mean_speed * 3.6, "amplitude": amp, "formed": bool(formed),
            "formed_at": float(above[0]) * dt if len(above) else math.nan,
            "wave_speed_kmh": wave_speed(after[b].numpy(), L, dt, max_lag) * 3.6 if formed else math.nan,
            "min_speed": float(after[b].min()),
            "collisions": int(roll.collided[b].sum()),
        })
    return out


def wave_speed(speed: np.ndarray, length: float, dt: float, max_lag: float = 20.0) -> float:
    """Ground speed (m/s) of the waves in one ring's speeds ``(N, T)`` (see the module docstring)."""
    N, T = speed.shape
    dev = speed - speed.mean(axis=1, keepdims=True)
    n_fft = 1 << int(math.ceil(math.log2(2 * T)))
    spec = np.fft.rfft(dev, n_fft, axis=1)
    ahead = np.roll(spec, 1, axis=0)  # vehicle i - 1 (vehicle N - 1 for vehicle 0)
    # corr[k] = sum_t dev_{i-1}(t) dev_i(t + k), summed over the pairs
    corr = np.fft.irfft((np.conj(ahead) * spec).sum(axis=0), n_fft)
    kmax = min(int(max_lag / dt), T - 1)
    window = corr[1:kmax + 1] / (T - np.arange(1, kmax + 1))  # per overlapping sample: no bias to short lags
    j = int(np.argmax(window))
    lag = j + 1.0
    if 0 < j < len(window) - 1:  # parabolic refinement of the peak
        y0, y1, y2 = window[j - 1], window[j], window[j + 1]
        denom = y0 - 2 * y1 + y2
        if denom != 0:
            lag += 0.5 * (y0 - y2) / denom
    tau = lag * dt
    return float(speed.mean() - (length / N) / tau)


def time_space_figure(roll: ChainRollout, ring: int, path, title: str = "", every: int = 2, vmax: float | None = None):
    """Time-space diagram of one ring: every vehicle's trajectory (position mod L against time) as a
    line coloured by its speed, broken where it wraps round the ring."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    L = float(roll.ring_length[ring])
    x = torch.remainder(roll.positions()[ring], L)[:, ::every].double().numpy()  # (N, T')
    v = roll.speed[ring, :, ::every].double().numpy()
    t = np.arange(roll.speed.shape[-1])[::every] * roll.dt
    start = np.stack([np.broadcast_to(t[:-1], x[:, :-1].shape), x[:, :-1]], axis=-1)
    end = np.stack([np.broadcast_to(t[1:], x[:, 1:].shape), x[:, 1:]], axis=-1)
    keep = np.abs(x[:, 1:] - x[:, :-1]) < 0.5 * L  # a jump of about L is the wrap, not motion
    segments = np.stack([start, end], axis=-2)[keep]  # (S, 2, 2)
    colours = (0.5 * (v[:, 1:] + v[:, :-1]))[keep]
    fig, ax = plt.subplots(figsize=(8, 4))
    lines = LineCollection(segments, array=colours, cmap="RdYlGn", linewidths=0.9,
                           norm=plt.Normalize(0.0, vmax if vmax is not None else max(1.0, float(v.max()))))
    ax.add_collection(lines)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"position on the ring (m, L = {L:.0f})")
    ax.set_xlim(0, t[-1])
    ax.set_ylim(0, L)
    ax.set_title(title)
    fig.colorbar(lines, ax=ax, label="speed (m/s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
