"""Real platoons: NGSIM I-80 leader/follower pairs that chain into platoons of consecutive vehicles.

The I-80 extract (``../shared/data/ngsim_i80``, docs/data.md) holds pairs, one per follower. Two
pairs *chain* when one pair's leader is the other pair's follower in the same NGSIM period file
(``src``) and their times overlap: then the leader's leader, the leader and the follower drove in
one platoon. :func:`find_chains` follows those links to the maximal chains (first car, follower 1,
..., follower K), keeps the time window every pair of the chain covers (at least
``min_seconds``), and returns each chain as the periods of its followers cut to that window, with
the platoon columns set, ready for :func:`~carfollow.traffic.replay.replay_platoons` (the first
car replayed, every follower closed loop behind the simulated car ahead).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from ..data.dataset import DT, Period

log = logging.getLogger(__name__)


def find_chains(path: str | Path, min_seconds: float = 10.0, dt: float = DT) -> list[list[Period]]:
    """The maximal chains of the I-80 pairs at ``path`` (a folder with ``manifest.csv``), longest
    first; each a list of the followers' periods in platoon order, cut to the chain's common window.
    Raises FileNotFoundError when the folder or its manifest is missing."""
    from ..data.adapters import load_dataset

    path = Path(path)
    manifest_path = path / "manifest.csv"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{manifest_path}: no NGSIM I-80 manifest there")
    manifest = pd.read_csv(manifest_path)
    missing = [c for c in ("src", "follower", "leader") if c not in manifest.columns]
    if missing:
        raise ValueError(f"{manifest_path}: missing column(s) {missing}")
    ds = load_dataset(path, format="ngsim_i80")
    by_id = {p.period: p for p in ds.periods}
    pairs: dict[tuple[str, str], Period] = {}  # (src, follower) -> the follower's period
    leader_of: dict[tuple[str, str], str] = {}
    for row in manifest.itertuples(index=False):
        src, fol, lead = str(row.src), str(row.follower), str(row.leader)
        period = by_id.get(f"{src}:{fol}-{lead}")
        if period is not None:
            pairs[src, fol] = period
            leader_of[src, fol] = lead
    followers_of: dict[tuple[str, str], list[str]] = {}
    for (src, fol), lead in leader_of.items():
        followers_of.setdefault((src, lead), []).append(fol)
    chains = []
    for (src, fol), lead in sorted(leader_of.items()):
        if (src, lead) in pairs:
            continue  # not a chain's first pair: its leader follows someone in another pair
        for path_ in _paths(src, fol, followers_of):
            if len(path_) < 2:
                continue
            chain = _cut([pairs[src, f] for f in path_], min_seconds, dt)
            if chain is not None:
                chains.append(chain)
    chains.sort(key=lambda c: (-len(c), c[0].period))
    for k, chain in enumerate(chains):
        pid = f"i80-{k + 1}"
        chains[k] = [replace(p, platoon=pid, platoon_position=i + 1) for i, p in enumerate(chain)]
    return chains


def _paths(src: str, first: str, followers_of: dict) -> list[list[str]]:
    """Every maximal path of followers from ``first`` (a vehicle may lead two pairs at different times)."""
    nxt = followers_of.get((src, first), [])
    if not nxt:
        return [[first]]
    return [[first] + rest for f in sorted(nxt) for rest in _paths(src, f, followers_of)]


def _cut(periods: list[Period], min_seconds: float, dt: float) -> list[Period] | None:
    """The periods cut to the window they all cover; None when it is shorter than ``min_seconds``."""
    start = max(p.t0 for p in periods)
    end = min(p.t0 + (len(p) - 1) * dt for p in periods)
    if end - start < min_seconds - 1e-9:
        log.info("chain %s: common window %.1f s is under %.0f s; left out", [p.period for p in periods],
                 end - start, min_seconds)
        return None
    n = int(round((end - start) / dt)) + 1
    out = []
    for p in periods:
        i = int(round((start - p.t0) / dt))
        cut = slice(i, i + n)
        out.append(replace(p, v_leader=p.v_leader[cut], v_follower=p.v_follower[cut], spacing=p.spacing[cut],
                           a_follower=None if p.a_follower is None else p.a_follower[cut], t0=start))
    speed_gap = max(float(np.abs(b.v_leader - a.v_follower).max()) for a, b in zip(out, out[1:]))
    if speed_gap > 0.1:  # the leader of position k is the follower of position k - 1: the same car
        log.warning("chain %s: a leader's speed differs from its pair's follower's by %.3f m/s",
                    [p.period for p in out], speed_gap)
    return out


def replay_chains(policies: dict, chains: list[list[Period]]) -> dict:
    """Closed-loop replay of the chains by one model's drivers, error by platoon position.

    ``policies``: ``{driver: Policy}`` of one model. When every chain follower's driver has a model
    (a report calibrated on these I-80 followers) each drives itself (``mode`` ``own drivers``);
    otherwise every driver's model in turn drives every vehicle of every chain (``mode`` ``each
    driver's model drives the whole chain``: a pooled I-80 model, or the drivers of another
    dataset). Per position k (1 = right behind the replayed first car): the spacing RMSE (m) and
    spacing / speed RMSPE (Eq. 5/6) pooled over the chains that have a k-th follower, closed loop
    and open loop (each follower behind its observed leader), and collisions; ``by_position`` holds
    the median over the drivers whose models drove, ``per_driver`` each one.
    """
    from .replay import replay_platoons

    needed = {p.driver for c in chains for p in c}
    own = needed <= set(policies)
    drivers = ["(own)"] if own else sorted(policies)
    per_driver = {}
    for d in drivers:
        sums: dict = {}
        for chain in chains:
            runs = chain if own else [replace(p, driver=d) for p in chain]
            res = replay_platoons(policies if own else {d: policies[d]}, [runs])
            for label in ("closed", "open"):
                for k, m in res[f"{label}_by_position"].items():
                    obs = chain[k - 1]
                    acc = sums.setdefault((label, k), {"sse_s": 0.0, "sso_s": 0.0, "sse_v": 0.0, "sso_v": 0.0,
                                                        "se_m": 0.0, "n": 0, "chains": 0, "collisions": 0})
                    sso_s, sso_v = float((obs.spacing[1:] ** 2).sum()), float((obs.v_follower[1:] ** 2).sum())
                    acc["sse_s"] += m["spacing_rmspe"] ** 2 * sso_s
                    acc["sso_s"] += sso_s
                    acc["sse_v"] += m["speed_rmspe"] ** 2 * sso_v
                    acc["sso_v"] += sso_v
                    acc["se_m"] += m["spacing_mse"] * len(obs)
                    acc["n"] += len(obs)
                    acc["chains"] += 1
                    acc["collisions"] += m["collisions"]
        per_driver[d] = {k: {label: {"spacing_rmse": float(np.sqrt(a["se_m"] / a["n"])),
                                     "spacing_rmspe": float(np.sqrt(a["sse_s"] / a["sso_s"])),
                                     "speed_rmspe": float(np.sqrt(a["sse_v"] / a["sso_v"])),
                                     "collisions": a["collisions"], "chains": a["chains"]}
                             for (label, kk), a in sums.items() if kk == k}
                         for k in sorted({kk for _, kk in sums})}
    positions = sorted({k for v in per_driver.values() for k in v})
    by_position = {}
    for k in positions:
        by_position[k] = {}
        for label in ("closed", "open"):
            rows = [per_driver[d][k][label] for d in drivers]
            by_position[k][label] = {m: float(np.median([r[m] for r in rows]))
                                     for m in ("spacing_rmse", "spacing_rmspe", "speed_rmspe")}
            by_position[k][label]["collisions"] = int(sum(r["collisions"] for r in rows))
            by_position[k]["chains"] = rows[0]["chains"]
    return {"mode": "own drivers" if own else "each driver's model drives the whole chain", "drivers": len(drivers),
            "chains": len(chains), "followers": [len(c) for c in chains], "by_position": by_position,
            "per_driver": per_driver}
