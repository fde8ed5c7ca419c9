"""One model's results over its seeds, as the report's tables and figures read them.

``results["models"][m]["per_seed"]`` holds each seed's scores, checkpoints and calibration
diagnostics (:data:`carfollow.reproduce.PER_SEED_KEYS`). A kind without a seed (Loess) holds the first seed's
checkpoints under every seed: the same fit, counted once. Results without ``per_seed`` (written by
a single-seed run) are their own one seed.
"""

from __future__ import annotations

import numpy as np

from ..models.checkpoint import fit_key


def per_seed(res: dict) -> dict[str, dict]:
    """A model's per-seed entries; a run without ``per_seed`` is its one seed's top-level entries."""
    if res.get("per_seed"):
        return res["per_seed"]
    one = {"intra": res.get("intra", {}), "checkpoints": res.get("checkpoints", {}), "inter": res.get("inter")}
    return {"0": {**one, "diagnostics": res["diagnostics"]} if "diagnostics" in res else one}


def distinct_seeds(r: dict) -> list[dict]:
    """The entry's per-seed results, each distinct fit once (same checkpoints = same fit)."""
    out, seen = [], set()
    for seed_result in per_seed(r).values():
        key = fit_key(seed_result.get("checkpoints") or {})
        if seed_result.get("checkpoints") and key in seen:
            continue
        seen.add(key)
        out.append(seed_result)
    return out


def pooled_mse_collisions(intra: list[dict]) -> tuple[float | None, int, int]:
    """Spacing MSE pooled over every validation sample of every driver, and the collisions and
    periods summed over drivers, from one seed's per-driver validation scores."""
    samples = [s.get("samples") for s in intra]
    if intra and all(samples):
        mse = sum(s["spacing_mse"] * n for s, n in zip(intra, samples)) / sum(samples)
    else:
        mse = intra[0].get("spacing_mse") if len(intra) == 1 else None
    return mse, int(sum(s.get("collisions", 0) for s in intra)), int(sum(s.get("periods", 0) for s in intra))


def pooled_values(r: dict, metric: str) -> list:
    """One pooled driver's validation ``metric``, one value per distinct seed (None where the
    seed holds other than one driver)."""
    out = []
    for seed_result in distinct_seeds(r):
        intra = list((seed_result.get("intra") or {}).values())
        out.append(intra[0].get(metric) if len(intra) == 1 else None)
    return out


def intra_collisions(r: dict) -> tuple[int, int]:
    """Intra-driver validation collisions and periods summed over every distinct seed."""
    coll = periods = 0
    for seed_result in distinct_seeds(r):
        _, k, n = pooled_mse_collisions(list((seed_result.get("intra") or {}).values()))
        coll, periods = coll + k, periods + n
    return coll, periods


def inter_collisions(r: dict) -> tuple[int, int] | None:
    """Inter-driver collisions (off the diagonal) and periods summed over every distinct seed, or
    None without inter-driver validation. Every seed drives the same periods, so a seed's period
    count is the one ``collisions["inter_periods"]`` records."""
    per_seed_periods = (r.get("collisions") or {}).get("inter_periods")
    if per_seed_periods is None:
        return None
    coll = periods = 0
    for seed_result in distinct_seeds(r):
        matrix = (seed_result.get("inter") or {}).get("collisions")
        if matrix is not None:
            matrix = np.asarray(matrix)
            coll, periods = coll + int(matrix.sum() - np.trace(matrix)), periods + int(per_seed_periods)
    return coll, periods


def spread(values: list) -> tuple[float, float, float] | None:
    """Mean, lowest and highest of the finite values (one per seed), or None without any."""
    vals = np.array([v for v in values if v is not None], dtype=float)
    vals = vals[np.isfinite(vals)]
    return (float(vals.mean()), float(vals.min()), float(vals.max())) if len(vals) else None


def at_bounds(r: dict) -> dict[str, list[list[dict]]]:
    """Per driver, each distinct seed's parameters that ended at a bound (IDM's ``diagnostics``);
    a seed that recorded no diagnostics for the driver is left out of the count."""
    out: dict[str, list[list[dict]]] = {}
    for seed_result in distinct_seeds(r):
        for driver, diag in sorted((seed_result.get("diagnostics") or {}).items()):
            out.setdefault(driver, []).append(diag.get("at_bounds", []))
    return out
