"""The numbers behind every interval and paired test of the report, gathered per driver and seed.

``comparison_stage`` reads each model's per-seed results (``results["models"][m]["per_seed"]``
when the run has several seeds; otherwise the single seed's top-level entries), averages each
driver over the seeds, and computes with :mod:`carfollow.report.uncertainty`:

* ``ci[model][key]``: mean and 95 % bootstrap interval over drivers for ``intra_spacing_rmspe``,
  ``intra_speed_rmspe``, ``inter_spacing_rmspe`` and ``inter_speed_rmspe`` (inter: each
  calibration driver's mean over the other drivers, so the drivers stay the resampled unit);
* ``paired``: DDPGvRT against every other model (Wilcoxon signed-rank over drivers on the
  validation spacing RMSPE, Holm-corrected), with the floors beside them as references (tested
  too, but outside the Holm family: they are not claims about models);
* ``per_unit``: the per-driver (or per-period) values used, and ``per_seed_unit`` the values
  before the seed average, so every number can be recomputed from results.json.

With one pooled driver (NGSIM), the unit is the validation period: every seed's checkpoint is
rolled out on the validation periods and scored period by period (``evaluate(per_period=True)``).
"""

from __future__ import annotations

import logging

import numpy as np

from ..data.dataset import Dataset, PeriodBatch
from ..models import load_policy
from ..report import uncertainty as U
from ..report.seeds import per_seed
from ..sim.metrics import evaluate
from ..sim.simulator import simulate

log = logging.getLogger(__name__)

REFERENCE = "ddpg_vrt"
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


def comparison_stage(ds: Dataset, models: dict[str, dict], floors: dict[str, dict] | None,
                     seed: int = 0, styles: dict[str, str] | None = None) -> dict:
    floors = floors or {}
    clash = set(floors) & set(models)
    if clash:
        raise ValueError(f"model name(s) {sorted(clash)} are reserved for the report's reference rows")
    pooled = len(ds.drivers) == 1
    unit = "period" if pooled else "driver"
    per_seed_unit: dict[str, dict[str, dict[str, list[float]]]] = {}
    rows = {**{m: per_seed(r) for m, r in models.items()},
            **{f: {"0": {"intra": r.get("intra"), "inter": r.get("inter")}} for f, r in floors.items()}}
    for name, seeds in rows.items():
        per_seed_unit[name] = {k: _unit_values(seeds, k) for k in KEYS}
        if pooled:
            per = (_per_period(ds, seeds, ds.drivers[0]) if name in models else
                   {p: [v] for p, v in (floors[name].get("per_period") or {}).items()})
            per_seed_unit[name]["period_spacing_rmspe"] = per
    ci: dict[str, dict[str, dict]] = {}
    per_unit: dict[str, dict[str, dict[str, float]]] = {}
    for name, keys in per_seed_unit.items():
        per_unit[name] = {k: U.per_unit_mean(v) for k, v in keys.items()}
        ci[name] = {k: U.mean_ci(list(v.values()), seed=seed) for k, v in per_unit[name].items() if v}
    paired_key = "period_spacing_rmspe" if pooled else "intra_spacing_rmspe"
    values = {m: per_unit[m][paired_key] for m in per_unit}
    model_rows = U.paired_comparisons({m: values[m] for m in models}, REFERENCE, unit=unit)
    floor_rows = []
    if REFERENCE in values:
        for f in floors:
            row = {"reference": REFERENCE, "model": f, "unit": unit, "floor": True,
                   **U.paired_test(values[REFERENCE], values[f])}
            row["p_holm"] = float("nan")  # outside the family of model comparisons
            row["verdict"] = U.verdict(row["p"], row["signed_rank_sum"])
            floor_rows.append(row)
    speed_key = "period_spacing_rmspe" if pooled else "intra_speed_rmspe"  # per-period speed is not kept
    paired_speed = [] if pooled else U.paired_comparisons({m: per_unit[m][speed_key] for m in models}, REFERENCE,
                                                          unit=unit)
    # inter- vs intra-driver error per model, paired over calibration drivers, Holm over the models
    inter_vs_intra = [{"model": m, **U.paired_test(per_unit[m]["intra_spacing_rmspe"], per_unit[m]["inter_spacing_rmspe"])}
                      for m in models if per_unit[m]["inter_spacing_rmspe"]]
    for row, adj in zip(inter_vs_intra, U.holm([r["p"] for r in inter_vs_intra])):
        row["p_holm"] = float(adj)
        row["verdict"] = U.verdict(adj, row["signed_rank_sum"])  # "better": intra lower than inter
    # a reaction-time variant against its base model (the paper's reason to drop DDPGsRT), one test each
    variants = {}
    for rt, base in (("ddpg_srt", "ddpg_s"), ("nna_rt", "nna")):
        if rt in models and base in models:
            row = U.paired_test(values[rt], values[base])
            row["verdict"] = U.verdict(row["p"], row["signed_rank_sum"])  # "worse": the RT variant is less accurate
            variants[f"{rt}_vs_{base}"] = row
    seeds = sorted({s for r in models.values() for s in per_seed(r)}, key=int)
    return {"method": U.METHOD, "confidence": U.CONFIDENCE, "n_resamples": U.N_RESAMPLES, "alpha": U.ALPHA,
            "bootstrap_seed": seed, "seeds": seeds, "unit": unit, "paired_metric": paired_key,
            "reference": REFERENCE, "ci": ci, "paired": model_rows + floor_rows, "paired_speed": paired_speed,
            "inter_vs_intra": inter_vs_intra, "variants": variants, "per_unit": per_unit,
            "table4": table4_ci(per_seed(models[REFERENCE]), styles or {}, seed) if REFERENCE in models else None,
            "per_seed_unit": per_seed_unit}
