"""A traffic mix of driver archetypes: rings whose vehicles are drawn from calibrated drivers.

Each vehicle of a ring is, independently, an aggressive driver's model with probability
``share`` and a conservative driver's otherwise (the k-means styles of :mod:`carfollow.stats`),
the driver drawn uniformly within the style. Rings of several densities give points of the
fundamental diagram (flow against density) per share, and the waves' speed per share.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..data.dataset import DT
from ..sim.chain import Drivers, ring_start, simulate_ring
from ..sim.simulator import Policy
from .ring import ring_measures


def draw_mix(drivers_by_style: dict[str, Sequence[str]], share: float, n_rings: int, n_vehicles: int,
             rng: np.random.Generator) -> np.ndarray:
    """``(n_rings, n_vehicles)`` driver ids: aggressive with probability ``share``, else conservative."""
    aggr, cons = list(drivers_by_style.get("aggressive", [])), list(drivers_by_style.get("conservative", []))
    if (share > 0 and not aggr) or (share < 1 and not cons):
        raise ValueError(f"a share of {share} aggressive needs drivers of both styles; have "
                         f"{len(aggr)} aggressive and {len(cons)} conservative")
    is_aggr = rng.random((n_rings, n_vehicles)) < share
    pick_a = rng.integers(0, max(1, len(aggr)), (n_rings, n_vehicles))
    pick_c = rng.integers(0, max(1, len(cons)), (n_rings, n_vehicles))
    out = np.empty((n_rings, n_vehicles), dtype=object)
    for idx in np.ndindex(out.shape):
        out[idx] = aggr[pick_a[idx]] if is_aggr[idx] else cons[pick_c[idx]]
    return out


def mix_experiment(policies: dict[str, Policy], styles: dict[str, str], shares: Sequence[float],
                   densities: Sequence[float], n_vehicles: int, draws: int, duration: float, transient: float,
                   vehicle_length: float, kick: float, threshold: float, seed: int, dt: float = DT,
                   progress: bool = False) -> list[dict]:
    """Every (share, density, draw) ring in one batched rollout; one dict per ring with its share,
    driver ids and :func:`~carfollow.traffic.ring.ring_measures`."""
    known = [d for d in policies if d in styles]
    by_style = {s: [d for d in known if styles[d] == s] for s in ("aggressive", "conservative")}
    rng = np.random.default_rng(seed)
    ids, meta, lengths = [], [], []
    for share in shares:
        for rho in densities:
            drawn = draw_mix(by_style, share, draws, n_vehicles, rng)
            for r in range(draws):
                ids.append(drawn[r])
                meta.append({"share": float(share), "draw": r})
                lengths.append(1000.0 * n_vehicles / float(rho))
    order = sorted(policies)
    index = torch.as_tensor(np.vectorize(order.index)(np.stack(ids)), dtype=torch.long)
    drivers = Drivers([policies[d] for d in order], index)
    L = torch.tensor(lengths, dtype=torch.float64)
    speed0, spacing0 = ring_start(drivers, L, vehicle_length, kick=kick)
    steps = int(round(duration / dt)) + 1
    roll = simulate_ring(drivers, L, speed0, spacing0, steps, vehicle_length, dt, progress=progress, desc="traffic mix")
    rows = ring_measures(roll, transient, threshold)
    for row, m, drawn in zip(rows, meta, ids):
        row.update(m)
        row["aggressive_vehicles"] = int(sum(styles[d] == "aggressive" for d in drawn))
    return rows


def summarize_mix(rows: list[dict]) -> list[dict]:
    """Mean over the draws per (share, density): flow, mean speed, amplitude, wave speed (over the
    rings with waves), share of rings with waves, collisions."""
    out = []
    keys = sorted({(r["share"], round(r["density"], 6)) for r in rows})
    for share, rho in keys:
        g = [r for r in rows if r["share"] == share and round(r["density"], 6) == rho]
        waves = [r["wave_speed_kmh"] for r in g if r["formed"] and np.isfinite(r["wave_speed_kmh"])]
        out.append({"share": share, "density": rho, "flow": float(np.mean([r["flow"] for r in g])),
                    "mean_speed": float(np.mean([r["mean_speed"] for r in g])),
                    "amplitude": float(np.mean([r["amplitude"] for r in g])),
                    "waves": sum(r["formed"] for r in g), "rings": len(g),
                    "wave_speed_kmh": float(np.mean(waves)) if waves else float("nan"),
                    "collisions": int(sum(r["collisions"] for r in g))})
    return out


def fundamental_figure(summary: list[dict], path, title: str = ""):
    """Flow against density, one line per aggressive share."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    shares = sorted({r["share"] for r in summary})
    cmap = plt.get_cmap("coolwarm")
    for k, share in enumerate(shares):
        g = sorted((r for r in summary if r["share"] == share), key=lambda r: r["density"])
        ax.plot([r["density"] for r in g], [r["flow"] for r in g], "o-", color=cmap(1 - k / max(1, len(shares) - 1)),
                label=f"{100 * share:.0f}% aggressive")
    ax.set_xlabel("density (veh/km)")
    ax.set_ylabel("flow (veh/h)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
