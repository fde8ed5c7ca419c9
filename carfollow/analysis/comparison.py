"""The numbers behind every interval and paired test of the report, gathered per driver and seed.

``comparison_stage`` reads each model's per-seed results (``results["models"][m]["per_seed"]``
when the run has several seeds; otherwise the single seed's top-level entries) and each noisy
reference row's noise draws (``per_draw``, treated like seeds), averages each driver over the
seeds, and computes with :mod:`carfollow.analysis.uncertainty`:

* ``ci[name][key]``: mean, median and 95 % bootstrap interval of ``intra_spacing_rmspe`` and
  ``intra_speed_rmspe`` over drivers (:func:`~carfollow.analysis.uncertainty.mean_ci`), and of
  ``inter_spacing_rmspe`` and ``inter_speed_rmspe`` from a two-way bootstrap of the
  seed-averaged inter-driver matrix (calibration and target drivers resampled together,
  :func:`~carfollow.analysis.uncertainty.matrix_ci`);
* ``paired``: every pair of models (Wilcoxon signed-rank over drivers on the validation spacing
  RMSPE, Holm-corrected over all pairs), each row with the test's unit's mean and median
  difference, the difference of the headline's numbers (``headline_difference``) and
  ``direction_differs`` where the two point opposite ways; ``paired_speed`` the same on speed;
  ``paired_references``: every model against every reference row (tested alone, outside the
  Holm family: they are not claims about models);
* ``per_unit``: the per-driver (or per-period) values used, and ``per_seed_unit`` the values
  before the seed average, so every number can be recomputed from results.json.

All pairs rather than every model against one chosen model: the best model would have to be
chosen on the selection slice, which not every kind scores (Loess fits every calibration
period), and never on the validation periods the tests use.

With one pooled driver (NGSIM), the unit is the validation period: every seed's checkpoint is
rolled out on the validation periods and scored period by period (``evaluate(per_period=True)``),
while the headline prints the pooled driver's RMSPE over all its periods: the two can rank a pair
differently, and the row says so.
"""

from __future__ import annotations

import logging
import warnings

import numpy as np

from ..data.dataset import Dataset, PeriodBatch
from ..models import load_policy
from ..models.registry import reaction_time_pairs
from ..sim.metrics import evaluate
from ..sim.simulator import simulate
from . import seeds as S
from . import uncertainty as U
from .seeds import per_seed

log = logging.getLogger(__name__)

#: The model of Table 4 (the paper's, DDPGvRT).
TABLE4_MODEL = "ddpg_vrt"
KEYS = ("intra_spacing_rmspe", "intra_speed_rmspe", "inter_spacing_rmspe", "inter_speed_rmspe")


def _inter_rows(inter: dict | None, metric: str) -> dict[str, float]:
    """Each calibration driver's mean error on the other drivers (its row without the diagonal)."""
    if not inter:
        return {}
    mat = np.asarray(inter[metric], dtype=float)
    D = mat.shape[0]
    if D < 2:
        return {}
    off = ~np.eye(D, dtype=bool)
    return {d: float(np.nanmean(mat[i][off[i]])) for i, d in enumerate(inter["drivers"])}


def _unit_values(seeds: dict[str, dict], key: str) -> dict[str, list[float]]:
    """``{driver: [value per seed]}`` for one of :data:`KEYS`."""
    level, metric = key.split("_", 1)
    out: dict[str, list[float]] = {}
    for entry in seeds.values():
        vals = ({d: s.get(metric, np.nan) for d, s in (entry.get("intra") or {}).items()} if level == "intra"
                else _inter_rows(entry.get("inter"), metric))
        for d, v in vals.items():
            out.setdefault(d, []).append(float(v))
    return out


def _per_period(ds: Dataset, seeds: dict[str, dict], driver: str) -> dict[str, list[float]]:
    """``{period: [validation spacing RMSPE per seed]}`` of one pooled driver's checkpoints."""
    periods = ds.select(driver, split="validation").periods
    out: dict[str, list[float]] = {p.period: [] for p in periods}
    if not periods:
        return out
    batch = PeriodBatch.from_periods(periods)
    for entry in seeds.values():
        path = (entry.get("checkpoints") or {}).get(driver)
        if path is None:
            continue
        scores = evaluate(simulate(load_policy(path), batch), per_period=True)["spacing_rmspe"][0]
        for p, v in zip(periods, scores.double().tolist()):
            out[p.period].append(v)
    return out


def table4_ci(seeds: dict[str, dict], styles: dict[str, str], seed: int = 0) -> dict | None:
    """Table 4 with intervals: for calibration style a and validation style b, each calibration
    driver of style a contributes its mean error on the other drivers of style b (seeds averaged)."""
    labels = ("aggressive", "conservative")
    mats = [np.asarray(e["inter"]["spacing_rmspe"], dtype=float) for e in seeds.values() if e.get("inter")]
    if not mats or len(set(styles.values())) != 2:
        return None
    drivers = next(e["inter"]["drivers"] for e in seeds.values() if e.get("inter"))
    mat = np.mean(mats, axis=0)
    out: dict = {}
    own_vs_other: dict[str, dict[str, float]] = {"own": {}, "other": {}}
    for a in labels:
        out[a] = {}
        for b in labels:
            rows = {di: float(np.mean([mat[i, j] for j, dj in enumerate(drivers) if j != i and styles.get(dj) == b]))
                    for i, di in enumerate(drivers) if styles.get(di) == a
                    and any(j != i and styles.get(dj) == b for j, dj in enumerate(drivers))}
            out[a][b] = U.mean_ci(list(rows.values()), seed=seed)
            own_vs_other["own" if a == b else "other"].update(rows)
    # the style claim, paired over calibration drivers: error on their own style minus on the other
    out["test"] = U.paired_test(own_vs_other["own"], own_vs_other["other"])
    out["test"]["verdict"] = U.verdict(out["test"]["p"], out["test"]["signed_rank_sum"])
    return out


def _draws(row: dict) -> dict[str, dict]:
    """A reference row's noise draws as seeds (one draw: the row itself)."""
    if row.get("per_draw"):
        return row["per_draw"]
    return {"0": {"intra": row.get("intra"), "inter": row.get("inter"), "per_period": row.get("per_period")}}


def _inter_matrix(seeds: dict[str, dict], metric: str) -> np.ndarray | None:
    """The inter-driver matrix averaged over seeds cell by cell (NaN cells left out), or None."""
    mats = [np.asarray(e["inter"][metric], dtype=float) for e in seeds.values() if (e.get("inter") or {}).get(metric)]
    if not mats or mats[0].shape[0] < 2:
        return None
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a cell undefined in every seed stays NaN
        return np.nanmean(np.stack(mats), axis=0)


def _headline(ci: dict, row: dict, metric: str, pooled: bool) -> float:
    """The number the headline prints for a row: the mean over drivers, or on pooled data the
    pooled driver's value (mean over the seeds)."""
    if pooled:
        got = S.spread(S.pooled_values(row, metric))
        return got[0] if got else float("nan")
    return (ci.get(f"intra_{metric}") or {}).get("mean", float("nan"))


def _with_headline(rows: list[dict], headline: dict[str, float]) -> list[dict]:
    """Each pair row with the headline's difference and whether it points the other way than the test."""
    for row in rows:
        diff = headline.get(row["a"], np.nan) - headline.get(row["b"], np.nan)
        row["headline_difference"] = float(diff)
        row["direction_differs"] = bool(np.isfinite(diff) and diff != 0 and row["signed_rank_sum"] != 0
                                        and np.sign(diff) != np.sign(row["signed_rank_sum"]))
    return rows


def comparison_stage(ds: Dataset, models: dict[str, dict], floors: dict[str, dict] | None,
                     seed: int = 0, styles: dict[str, str] | None = None) -> dict:
    floors = floors or {}
    clash = set(floors) & set(models)
    if clash:
        raise ValueError(f"model name(s) {sorted(clash)} are reserved for the report's reference rows")
    pooled = len(ds.drivers) == 1
    unit = "period" if pooled else "driver"
    per_seed_unit: dict[str, dict[str, dict[str, list[float]]]] = {}
    rows = {**{m: per_seed(r) for m, r in models.items()}, **{f: _draws(r) for f, r in floors.items()}}
    for name, seeds in rows.items():
        per_seed_unit[name] = {k: _unit_values(seeds, k) for k in KEYS}
        if pooled:
            per = (_per_period(ds, seeds, ds.drivers[0]) if name in models else
                   {p: [d["per_period"][p] for d in seeds.values()] for p in (floors[name].get("per_period") or {})})
            per_seed_unit[name]["period_spacing_rmspe"] = per
    ci: dict[str, dict[str, dict]] = {}
    per_unit: dict[str, dict[str, dict[str, float]]] = {}
    for name, keys in per_seed_unit.items():
        per_unit[name] = {k: U.per_unit_mean(v) for k, v in keys.items()}
        ci[name] = {k: U.mean_ci(list(v.values()), seed=seed) for k, v in per_unit[name].items()
                    if v and not k.startswith("inter_")}
        for metric in ("spacing_rmspe", "speed_rmspe"):
            mat = _inter_matrix(rows[name], metric)
            if mat is not None:
                ci[name][f"inter_{metric}"] = U.matrix_ci(mat, seed=seed)
    paired_key = "period_spacing_rmspe" if pooled else "intra_spacing_rmspe"
    values = {m: per_unit[m][paired_key] for m in per_unit}
    source = {**models, **floors}
    headline = {name: _headline(ci[name], source[name], "spacing_rmspe", pooled) for name in source}
    model_rows = _with_headline(U.all_pairs({m: values[m] for m in models}, unit=unit), headline)
    reference_rows = []
    for m in models:
        for f in floors:
            row = {"a": m, "b": f, "unit": unit, "reference_row": True, **U.paired_test(values[m], values[f])}
            row["p_holm"] = float("nan")  # outside the family of model comparisons
            row["verdict"] = U.verdict(row["p"], row["signed_rank_sum"])
            reference_rows.append(row)
    _with_headline(reference_rows, headline)
    paired_speed = []
    if not pooled:  # per-period speed is not kept
        speed_headline = {name: _headline(ci[name], source[name], "speed_rmspe", pooled) for name in source}
        paired_speed = _with_headline(U.all_pairs({m: per_unit[m]["intra_speed_rmspe"] for m in models}, unit=unit),
                                      speed_headline)
    # inter- vs intra-driver error per model, paired over calibration drivers, Holm over the models
    inter_vs_intra = [{"model": m, **U.paired_test(per_unit[m]["intra_spacing_rmspe"], per_unit[m]["inter_spacing_rmspe"])}
                      for m in models if per_unit[m]["inter_spacing_rmspe"]]
    for row, adj in zip(inter_vs_intra, U.holm([r["p"] for r in inter_vs_intra])):
        row["p_holm"] = float(adj)
        row["verdict"] = U.verdict(adj, row["signed_rank_sum"])  # "better": intra lower than inter
    # a reaction-time variant against its base model (the paper's reason to drop DDPGsRT), one test each
    variants = {}
    for rt, base in reaction_time_pairs():
        if rt in models and base in models:
            row = U.paired_test(values[rt], values[base])
            row["verdict"] = U.verdict(row["p"], row["signed_rank_sum"])  # "worse": the RT variant is less accurate
            variants[f"{rt}_vs_{base}"] = row
    seeds = sorted({s for r in models.values() for s in per_seed(r)}, key=int)
    return {"method": U.METHOD, "confidence": U.CONFIDENCE, "n_resamples": U.N_RESAMPLES, "alpha": U.ALPHA,
            "bootstrap_seed": seed, "seeds": seeds, "unit": unit, "paired_metric": paired_key,
            "family": f"all {len(model_rows)} pairs of the {len(models)} models, Holm over all pairs",
            "ci": ci, "paired": model_rows, "paired_references": reference_rows, "paired_speed": paired_speed,
            "inter_vs_intra": inter_vs_intra, "variants": variants, "per_unit": per_unit,
            "table4": table4_ci(per_seed(models[TABLE4_MODEL]), styles or {}, seed) if TABLE4_MODEL in models else None,
            "per_seed_unit": per_seed_unit}
