"""How sure a reported number is: bootstrap intervals over drivers and paired tests between models.

Every table and figure of the report shows a mean with a 95 % bootstrap confidence interval, and
the comparison of DDPGvRT with each other model is a paired test, all from :mod:`scipy.stats`:

* **Unit of resampling: the driver.** With several seeds, each driver's value is first averaged
  over the seeds (the seeds of one driver are not independent draws of drivers), then the
  drivers are resampled (:func:`scipy.stats.bootstrap`, BCa, seeded ``numpy`` Generator; the
  percentile method where BCa is degenerate, e.g. every driver equal). The interval therefore
  answers "how much would the mean move with other drivers like these", with the seed-to-seed
  spread averaged inside each driver; it is not a two-level resample. ``METHOD`` records this in
  results.json.
* **Paired test: Wilcoxon signed-rank** (:func:`scipy.stats.wilcoxon`, two-sided) on the
  per-driver validation spacing RMSPE (averaged over seeds per driver) of DDPGvRT and of each
  other model, over the drivers both have a finite value for; zero differences are dropped
  (``zero_method="wilcox"``, scipy's default) and a pair with no non-zero difference gets p = 1.
  On pooled data with a single driver, the units are the validation periods instead.
* **Holm's step-down correction** over the pairs (:func:`holm`, eight lines: scipy has no Holm
  and statsmodels would be a large dependency for it). Verdict at 5 %: ``better`` (DDPGvRT's
  error is lower), ``worse``, or ``not distinguishable``; the direction is the sign of the
  signed-rank sum.

Undefined values (NaN, e.g. the speed RMSPE of a driver whose periods all stand still,
:mod:`carfollow.sim.metrics`) are counted and left out.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
N_RESAMPLES = 9999
ALPHA = 0.05
METHOD = ("per-driver mean over seeds, then a BCa bootstrap over drivers (scipy.stats.bootstrap, "
          "percentile where BCa is degenerate); paired Wilcoxon signed-rank over drivers (over validation "
          "periods for pooled data), Holm-corrected")


def per_unit_mean(values: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """Each unit's (driver's) mean over its seeds, NaN seeds left out (NaN if none is defined)."""
    out = {}
    for unit, vals in values.items():
        v = np.asarray(vals, dtype=float).ravel()
        v = v[np.isfinite(v)]
        out[unit] = float(v.mean()) if len(v) else float("nan")
    return out


def mean_ci(values, seed: int = 0, confidence: float = CONFIDENCE, n_resamples: int = N_RESAMPLES) -> dict:
    """Mean and bootstrap confidence interval of ``values`` (one per driver; NaN left out).

    Returns ``{"mean", "low", "high", "n", "undefined", "method"}``; the interval is NaN with fewer
    than two defined values.
    """
    x = np.asarray(values, dtype=float).ravel()
    undefined = int((~np.isfinite(x)).sum())
    x = x[np.isfinite(x)]
    out = {"mean": float(x.mean()) if len(x) else float("nan"), "low": float("nan"), "high": float("nan"),
           "n": int(len(x)), "undefined": undefined, "method": None}
    if len(x) < 2:
        return out
    if np.all(x == x[0]):
        out.update(low=float(x[0]), high=float(x[0]), method="degenerate")
        return out
    for method in ("BCa", "percentile"):
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # BCa's degenerate-distribution warning: the fallback handles it
            res = stats.bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                                  method=method, rng=np.random.default_rng(seed))
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if np.isfinite(low) and np.isfinite(high):
            out.update(low=low, high=high, method=method)
            break
    return out


def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values, in the input order; NaN stays NaN and is not counted."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full_like(p, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    m = len(ok)
    order = ok[np.argsort(p[ok], kind="stable")]
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def verdict(adjusted_p: float, signed_rank_sum: float, alpha: float = ALPHA) -> str:
    """``better`` / ``worse`` (the reference model's error lower / higher) or ``not distinguishable``."""
    if not np.isfinite(adjusted_p) or adjusted_p >= alpha or signed_rank_sum == 0:
        return "not distinguishable"
    return "better" if signed_rank_sum < 0 else "worse"


def signed_rank_sum(diff: np.ndarray) -> float:
    """Sum of the signed ranks of the non-zero differences (negative: the first model lower)."""
    d = diff[diff != 0]
    if len(d) == 0:
        return 0.0
    return float((np.sign(d) * stats.rankdata(np.abs(d))).sum())


def paired_test(ref: Mapping[str, float], other: Mapping[str, float]) -> dict:
    """Wilcoxon signed-rank test of ``ref - other`` over the units both define (finite values)."""
    units = [u for u in ref if u in other and np.isfinite(ref[u]) and np.isfinite(other[u])]
    a = np.array([ref[u] for u in units], dtype=float)
    b = np.array([other[u] for u in units], dtype=float)
    diff = a - b
    out = {"n": len(units), "nonzero": int((diff != 0).sum()), "median_difference": float("nan"),
           "statistic": float("nan"), "p": float("nan"), "signed_rank_sum": signed_rank_sum(diff)}
    if len(units) == 0:
        return out
    out["median_difference"] = float(np.median(diff))
    if out["nonzero"] == 0:
        out.update(statistic=0.0, p=1.0)  # identical on every unit: nothing tells them apart
        return out
    res = stats.wilcoxon(a, b, zero_method="wilcox", alternative="two-sided")
    out.update(statistic=float(res.statistic), p=float(res.pvalue))
    return out


def paired_comparisons(per_unit: Mapping[str, Mapping[str, float]], reference: str, alpha: float = ALPHA,
                       unit: str = "driver") -> list[dict]:
    """The reference model against every other model (one row each), Holm-corrected over the rows.

    ``per_unit``: ``{model: {unit: value}}`` (a driver's value averaged over seeds already).
    """
    if reference not in per_unit:
        return []
    rows = [{"reference": reference, "model": m, "unit": unit, **paired_test(per_unit[reference], per_unit[m])}
            for m in per_unit if m != reference]
    for row, adj in zip(rows, holm([r["p"] for r in rows])):
        row["p_holm"] = float(adj)
        row["verdict"] = verdict(adj, row["signed_rank_sum"], alpha)
    return rows
