"""How sure a reported number is: bootstrap intervals over drivers and paired tests between models.

Every table and figure of the report shows a mean with a 95 % bootstrap confidence interval (and
the median beside it: the errors are skewed), and every pair of models is compared by a paired
test, all from :mod:`scipy.stats`:

* **Intra-driver values: the driver is resampled.** With several seeds, each driver's value is
  first averaged over the seeds (the seeds of one driver are not independent draws of drivers),
  then the drivers are resampled (:func:`mean_ci`: :func:`scipy.stats.bootstrap`, BCa, seeded
  ``numpy`` Generator; the percentile method where BCa is degenerate, e.g. every driver equal).
  The interval answers "how much would the mean move with other drivers like these", with the
  seed-to-seed spread averaged inside each driver; it is not a two-level resample over seeds.
* **Inter-driver values: a two-way bootstrap over drivers** (:func:`matrix_ci`). An inter-driver
  matrix crosses calibration drivers (rows) with target drivers (columns); both are samples of
  the same drivers, so one resample of driver indices picks the rows *and* the columns (the
  sub-matrix ``M[i][:, i]``), and the statistic is the mean of its off-diagonal cells (a pair of
  one driver with itself, also when a driver is drawn twice, is intra-driver and left out).
  Resampling rows only would treat the target drivers as fixed and understate the interval.
  The matrix is averaged over the seeds cell by cell first. Same scipy bootstrap, the statistic
  indexing the matrix with the resampled indices.
* **Paired test: Wilcoxon signed-rank** (:func:`scipy.stats.wilcoxon`, two-sided) on the
  per-driver values (averaged over seeds per driver) of two models, over the drivers both have a
  finite value for; zero differences are dropped (``zero_method="wilcox"``, scipy's default) and
  a pair with no non-zero difference gets p = 1. On pooled data with a single driver, the units
  are the validation periods instead.
* **Holm's step-down correction** over the whole family of model pairs (:func:`holm`, eight
  lines: scipy has no Holm and statsmodels would be a large dependency for it). Verdict at 5 %:
  ``better`` (the first model's error is lower), ``worse``, or ``not distinguishable``; the
  direction is the sign of the signed-rank sum.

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
METHOD = ("intra-driver: per-driver mean over seeds, then a BCa bootstrap over drivers; inter-driver: the "
          "matrix averaged over seeds cell by cell, then a two-way BCa bootstrap over drivers (one resample of "
          "driver indices picks the calibration rows and the target columns, off-diagonal pairs averaged); "
          "scipy.stats.bootstrap, percentile where BCa is degenerate; paired Wilcoxon signed-rank over drivers "
          "(over validation periods for pooled data) for every pair of models, Holm-corrected over all pairs")


def per_unit_mean(values: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """Each unit's (driver's) mean over its seeds, NaN seeds left out (NaN if none is defined)."""
    out = {}
    for unit, vals in values.items():
        v = np.asarray(vals, dtype=float).ravel()
        v = v[np.isfinite(v)]
        out[unit] = float(v.mean()) if len(v) else float("nan")
    return out


def _bootstrap(data: np.ndarray, statistic, out: dict, seed: int, confidence: float, n_resamples: int,
               vectorized: bool = True) -> dict:
    """``out`` with scipy's BCa interval of ``statistic`` over ``data`` (percentile where BCa fails)."""
    for method in ("BCa", "percentile"):
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # BCa's degenerate-distribution warning: the fallback handles it
            res = stats.bootstrap((data,), statistic, confidence_level=confidence, n_resamples=n_resamples,
                                  method=method, vectorized=vectorized, rng=np.random.default_rng(seed))
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if np.isfinite(low) and np.isfinite(high):
            out.update(low=low, high=high, method=method)
            break
    return out


def mean_ci(values, seed: int = 0, confidence: float = CONFIDENCE, n_resamples: int = N_RESAMPLES) -> dict:
    """Mean, median and bootstrap confidence interval of the mean of ``values`` (one per driver;
    NaN left out).

    Returns ``{"mean", "median", "low", "high", "n", "undefined", "method"}``; the interval is NaN
    with fewer than two defined values.
    """
    x = np.asarray(values, dtype=float).ravel()
    undefined = int((~np.isfinite(x)).sum())
    x = x[np.isfinite(x)]
    out = {"mean": float(x.mean()) if len(x) else float("nan"),
           "median": float(np.median(x)) if len(x) else float("nan"), "low": float("nan"), "high": float("nan"),
           "n": int(len(x)), "undefined": undefined, "method": None}
    if len(x) < 2:
        return out
    if np.all(x == x[0]):
        out.update(low=float(x[0]), high=float(x[0]), method="degenerate")
        return out
    return _bootstrap(x, np.mean, out, seed, confidence, n_resamples)


def off_diagonal(matrix) -> np.ndarray:
    """A square matrix's cells off the diagonal, as a flat array."""
    m = np.asarray(matrix, dtype=float)
    return m[~np.eye(m.shape[0], dtype=bool)]


def matrix_ci(matrix, seed: int = 0, confidence: float = CONFIDENCE, n_resamples: int = N_RESAMPLES) -> dict:
    """Mean (and median) of an inter-driver matrix's off-diagonal cells with a two-way bootstrap
    interval: driver indices are resampled once and pick both the rows (calibration drivers) and
    the columns (target drivers); a cell pairing a driver with itself is left out, also when the
    resample draws a driver twice. NaN cells are left out (``undefined`` counts them).

    Same keys as :func:`mean_ci`; ``n`` is the number of drivers (the resampled unit).
    """
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"an inter-driver matrix must be square, got shape {m.shape}")
    D = m.shape[0]
    cells = off_diagonal(m) if D else np.array([])
    fine = cells[np.isfinite(cells)]
    out = {"mean": float(fine.mean()) if len(fine) else float("nan"),
           "median": float(np.median(fine)) if len(fine) else float("nan"), "low": float("nan"),
           "high": float("nan"), "n": int(D), "undefined": int((~np.isfinite(cells)).sum()), "method": None}
    if D < 3 or not len(fine):  # two drivers resampled are one pair or none: no interval
        return out
    if np.all(fine == fine[0]):
        out.update(low=float(fine[0]), high=float(fine[0]), method="degenerate")
        return out
    finite = np.isfinite(m)
    values = np.where(finite, m, 0.0)

    def statistic(idx, axis=-1):
        idx = np.moveaxis(np.asarray(idx, dtype=int), axis, -1)
        rows, cols = idx[..., :, None], idx[..., None, :]
        keep = (rows != cols) & finite[rows, cols]
        total = np.where(keep, values[rows, cols], 0.0).sum(axis=(-2, -1))
        count = keep.sum(axis=(-2, -1))
        # a resample that drew one driver every time holds no pair (with 6 drivers about 1 in 7800
        # resamples): it takes the sample's mean, where a NaN would void the whole interval
        return np.where(count > 0, total / np.maximum(count, 1), out["mean"])

    return _bootstrap(np.arange(D), statistic, out, seed, confidence, n_resamples)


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
    """Wilcoxon signed-rank test of ``ref - other`` over the units both define (finite values), with
    the mean and median of the differences."""
    units = [u for u in ref if u in other and np.isfinite(ref[u]) and np.isfinite(other[u])]
    a = np.array([ref[u] for u in units], dtype=float)
    b = np.array([other[u] for u in units], dtype=float)
    diff = a - b
    out = {"n": len(units), "nonzero": int((diff != 0).sum()), "mean_difference": float("nan"),
           "median_difference": float("nan"), "statistic": float("nan"), "p": float("nan"),
           "signed_rank_sum": signed_rank_sum(diff)}
    if len(units) == 0:
        return out
    out["mean_difference"], out["median_difference"] = float(np.mean(diff)), float(np.median(diff))
    if out["nonzero"] == 0:
        out.update(statistic=0.0, p=1.0)  # identical on every unit: nothing tells them apart
        return out
    res = stats.wilcoxon(a, b, zero_method="wilcox", alternative="two-sided")
    out.update(statistic=float(res.statistic), p=float(res.pvalue))
    return out


def all_pairs(per_unit: Mapping[str, Mapping[str, float]], alpha: float = ALPHA, unit: str = "driver") -> list[dict]:
    """Every pair of models ``(a, b)``, ``a`` before ``b`` in ``per_unit``'s order: a paired test of
    ``a - b`` per pair (its ``mean_difference`` and ``median_difference`` over the shared units, the
    unit of the test) and Holm's correction over the whole family of pairs. ``verdict`` is for
    ``a`` (``better``: a's error is lower)."""
    names = list(per_unit)
    rows = [{"a": a, "b": b, "unit": unit, **paired_test(per_unit[a], per_unit[b])}
            for i, a in enumerate(names) for b in names[i + 1:]]
    for row, adj in zip(rows, holm([r["p"] for r in rows])):
        row["p_holm"] = float(adj)
        row["verdict"] = verdict(adj, row["signed_rank_sum"], alpha)
    return rows


FLIP = {"better": "worse", "worse": "better", "not distinguishable": "not distinguishable"}


def from_side(row: dict, model: str) -> dict:
    """A pair row of :func:`all_pairs` read from ``model``'s side: ``a`` is ``model`` (differences,
    signed-rank sum and verdict flipped when it was ``b``)."""
    if row["a"] == model:
        return dict(row)
    if row["b"] != model:
        raise ValueError(f"{model} is not in the pair {row['a']} vs {row['b']}")
    out = {**row, "a": model, "b": row["a"], "verdict": FLIP[row["verdict"]]}
    for key in ("median_difference", "mean_difference", "signed_rank_sum", "headline_difference"):
        if key in row and row[key] is not None:
            out[key] = -row[key]
    return out
