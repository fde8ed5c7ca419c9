"""REPORT.md: every table and figure, the paper's numbers beside ours, and what they support."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from ..analysis import seeds as S
from ..analysis import uncertainty as U
from ..analysis.uncertainty import mean_ci
from ..data.dataset import Dataset
from ..models import all_kinds, get_kind, load_checkpoint
from . import figures as F
from .claims import beyond_paper_md, claims_md

log = logging.getLogger(__name__)

#: Published figures (Zhu, Wang & Wang 2018): Table 1, the abstract's DDPGvRT errors, Table 4.
PAPER_TABLE1 = {
    "aggressive": {"gap": 15.90, "speed": 10.50, "abs_rel_speed": 0.76, "time_gap": 1.73, "abs_acc": 0.35,
                   "stopped_fraction": 0.0139},
    "conservative": {"gap": 20.10, "speed": 9.20, "abs_rel_speed": 0.81, "time_gap": 2.28, "abs_acc": 0.31,
                     "stopped_fraction": 0.0138},
    "all": {"gap": 17.53, "speed": 9.99, "abs_rel_speed": 0.78, "time_gap": 1.94, "abs_acc": 0.34,
            "stopped_fraction": 0.0138},
}
PAPER_DDPGVRT = {"spacing_rmspe": 0.18, "speed_rmspe": 0.05}
PAPER_TABLE4 = {"aggressive": {"aggressive": 0.1984, "conservative": 0.2398},
                "conservative": {"aggressive": 0.2705, "conservative": 0.2259}}
#: FollowNet (Chen et al., Sci. Data 10:828, 2023), NGSIM test set: spacing MSE (m^2) and
#: collisions per thousand events, as published (../shared/data/README.md).
FOLLOWNET_NGSIM = {"GHR": (62.18, 0.0), "IDM": (54.97, 0.0), "NN": (29.00, 3.46), "LSTM": (23.86, 17.30),
                   "DDPG": (46.93, 0.0)}
TABLE1_ROWS = [("gap", "Space gap (m)"), ("speed", "Speed (m/s)"), ("abs_rel_speed", "Abs. relative speed (m/s)"),
               ("time_gap", "Time gap (s)"), ("abs_acc", "Abs. acceleration (m/s²)"),
               ("stopped_fraction", "Stopped fraction")]


def _f(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    return f"{x:.{digits}f}"


def training_payload(results: dict, model: str, driver: str) -> dict | None:
    entry = results["models"].get(model)
    if not entry or driver not in entry["checkpoints"]:
        return None
    return load_checkpoint(entry["checkpoints"][driver])


def _episodic(entry: dict) -> bool:
    """Whether a model's kind fits by episodes (Figure 6 draws their training curves)."""
    try:
        return get_kind(entry.get("kind") or "").episodic
    except KeyError:  # a results.json of a kind not installed here
        return False


def figure6_model(results: dict, wanted: str | None) -> str | None:
    """The model whose training curves make Figure 6: ``wanted`` if it ran, else a DDPG variant
    that ran (None: no DDPG model ran, no Figure 6)."""
    models = results["models"]
    if wanted and wanted in models:
        return wanted
    ddpg = [m for m in models if _episodic(models[m])]
    # the episodic kinds' own models in their declared order (the paper's DDPGs first), else any that ran
    preference = [m for k in all_kinds() if k.episodic for m in k.models]
    choice = next((m for m in preference if m in ddpg), ddpg[0] if ddpg else None)
    if wanted:
        log.warning("figure6_model=%s did not run; Figure 6 shows %s", wanted, choice or "nothing (no DDPG model ran)")
    return choice


#: The settings the report's first lines name for each kind (resolved, as the jobs ran them).
KIND_SETTINGS = {
    "ddpg": lambda c: (f"{c['episodes']} DDPG episode{'s' if c['episodes'] != 1 else ''} (replay start "
                       f"{c['replay_start']}, {c['periods_per_episode']} periods per episode)"),
    "idm": lambda c: (f"GA population {c['population']}, at most {c['max_generations']} generations (stall "
                      f"{c['stall_generations']}), {c['runs']} run{'s' if c['runs'] != 1 else ''}"),
    "nna": lambda c: f"{c['epochs']} epochs",
    "rnn": lambda c: f"{c['epochs']} epochs",
    "loess": lambda c: f"span {c['span']}",
    "zero": lambda c: "nothing to fit",
}


def what_ran_md(ran: dict) -> str:
    """The report's first line: what ran, from the resolved configuration (an override shows here)."""
    data = ran["data"]
    seeds = ran["seeds"]
    parts = [f"{data['drivers']} driver{'s' if data['drivers'] != 1 else ''}, {data['periods']} periods "
             f"({data['calibration']} calibration / {data['validation']} validation)",
             f"seed{'s' if len(seeds) != 1 else ''} {', '.join(map(str, seeds))}",
             f"selection slice: the last {ran['selection_holdout']:.0%} of each driver's calibration periods"]
    groups: dict[str, list[str]] = {}
    for m, entry in ran["models"].items():
        describe = KIND_SETTINGS.get(entry["kind"])
        text = describe(entry["settings"]) if describe else entry["kind"]
        groups.setdefault(text, []).append(F.label(m))
    parts += [f"{', '.join(ms)}: {text}" for text, ms in groups.items()]
    adapt = ran.get("adaptivity")
    if adapt:
        parts.append(f"adaptivity: {adapt['model_label']} of {adapt['n_drivers']} driver"
                     f"{'s' if adapt['n_drivers'] != 1 else ''}, {adapt['episodes']} retraining episodes")
    return "**What ran** (from the resolved configuration): " + "; ".join(parts) + "."


def make_figures(results: dict, ds: Dataset, out: Path, cfg) -> dict[str, str]:
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    made = {"fig3": fig_dir / "fig3_speed_gap.png"}
    made["fig7"] = F.fig7_errors(results, fig_dir / "fig7_validation_errors.png")
    made["fig9_spacing"] = F.fig9_matrices(results, "spacing_rmspe", fig_dir / "fig9_inter_driver_spacing.png")
    made["fig9_speed"] = F.fig9_matrices(results, "speed_rmspe", fig_dir / "fig9_inter_driver_speed.png")
    driver = ds.drivers[0]
    # the configured models that ran, else the first three that ran (a run of a subset of models)
    fig8 = [m for m in cfg.figure8_models if m in results["models"]] or list(results["models"])[:3]
    made["fig8"] = F.fig8_trajectories(results, ds, driver, fig8, fig_dir / "fig8_trajectories.png")
    fig6 = figure6_model(results, cfg.figure6_model)
    payload = training_payload(results, fig6, driver) if fig6 else None
    made["fig6"] = F.fig6_training(payload, driver, fig6, fig_dir / "fig6_training_curves.png") if fig6 else None
    made["fig10"] = F.fig10_adaptivity(results.get("adaptivity"), fig_dir / "fig10_adaptivity.png")
    return {k: str(Path(v).relative_to(out)) for k, v in made.items() if v is not None and Path(v).exists()}


def table1_md(t1: dict) -> str:
    head = "| Statistic (mean) | " + " | ".join(f"{s} (ours) | {s} (paper)" for s in ("aggressive", "conservative", "all")) + " |"
    sep = "|---" * 7 + "|"
    lines = [head, sep]
    for key, name in TABLE1_ROWS:
        digits = 4 if key == "stopped_fraction" else 2
        cells = []
        for s in ("aggressive", "conservative", "all"):
            cells += [_f(t1.get(s, {}).get(key), digits), _f(PAPER_TABLE1[s][key], digits)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _ci(c: dict | None, digits: int = 3, median: bool = False) -> str:
    """``mean [low, high]`` of a :func:`carfollow.analysis.uncertainty.mean_ci` dict, with
    ``; median m`` after it when ``median`` (and the dict has one)."""
    if not c or c.get("mean") is None or not np.isfinite(c["mean"]):
        return "–"
    text = f"{_f(c['mean'], digits)} [{_f(c.get('low'), digits)}, {_f(c.get('high'), digits)}]"
    if median and c.get("median") is not None:
        text += f"; median {_f(c['median'], digits)}"
    return text + (f" ({c['undefined']} undef.)" if c.get("undefined") else "")


def _interval_note(results: dict) -> str:
    comp = results.get("comparison") or {}
    seeds = comp.get("seeds") or ["0"]
    several = len(seeds) > 1
    n_seeds = f"{len(seeds)} seed{'s' if several else ''}"
    if comp.get("unit") == "period":
        text = (f"Mean [95 % BCa bootstrap confidence interval, scipy.stats] over the validation periods (one pooled "
                f"driver; {n_seeds}); median after it. Only the periods are resampled, not the seeds.")
    else:
        text = (f"Mean [95 % BCa bootstrap confidence interval, scipy.stats]; median after it; {n_seeds}. Intra-driver: "
                f"over drivers ({'each driver averaged over the seeds first, then ' if several else ''}the drivers "
                "resampled). Inter-driver: the mean of the matrix's off-diagonal cells "
                f"({'averaged over the seeds cell by cell first; ' if several else ''}median: of the cells), with a "
                "two-way bootstrap: one resample of drivers picks both the calibration drivers (rows) and the "
                "target drivers (columns). Only drivers are resampled, never the seeds.")
    return (text + " Undefined values (NaN: a set whose observed speeds are all zero) are counted and left out."
            + (" The pooled driver's own value is the mean over the seeds [lowest, highest seed]."
               if several and comp.get("unit") == "period" else "")
            + (" Collisions are counted over every seed's models (a kind without a seed, Loess, once)."
               if several else ""))


#: A model colliding in more than this share of its validation periods has not learnt to follow.
NOT_FOLLOWING_COLLISIONS = 0.10


def _mean_intra_spacing(results: dict, name: str, r: dict) -> float | None:
    """The intra-driver spacing RMSPE the headline prints for a model or reference row: the
    comparison's mean (over drivers, each averaged over its seeds), else the run's own mean."""
    got = ((results.get("comparison") or {}).get("ci") or {}).get(name, {}).get("intra_spacing_rmspe")
    if got and got.get("mean") is not None:
        return float(got["mean"])
    own = (r.get("intra_mean") or {}).get("spacing_rmspe")
    return float(own["mean"]) if own and own.get("mean") is not None else None


def not_following(results: dict) -> dict[str, str]:
    """Models that have not learnt to follow at this run's size, with why: more than 10 % of their
    validation periods collide, or their spacing RMSPE is above zero acceleration's."""
    floors = results.get("floors") or {}
    zero_name = "zero_acceleration" if "zero_acceleration" in floors else "zero"
    zero = floors.get("zero_acceleration") or results["models"].get("zero")
    zero_err = _mean_intra_spacing(results, zero_name, zero) if zero else None
    out = {}
    for m, r in results["models"].items():
        if m == "zero":
            continue
        coll, n = S.intra_collisions(r)
        err = _mean_intra_spacing(results, m, r)
        why = []
        if n and coll > NOT_FOLLOWING_COLLISIONS * n:
            why.append(f"collides in {coll}/{n} validation periods")
        if zero_err is not None and err is not None and err > zero_err:
            why.append(f"spacing RMSPE {_f(err)} is above zero acceleration's {_f(zero_err)}")
        if why:
            out[m] = "; ".join(why)
    return out


def not_following_md(results: dict, bad: dict[str, str] | None = None) -> str:
    """The note on :func:`not_following`'s models (``bad``: its result, when the caller has it)."""
    bad = not_following(results) if bad is None else bad
    if not bad:
        return ""
    names = ", ".join(f"{F.label(m)} ({why})" for m, why in bad.items())
    # the same words must fit a quick run (too few episodes) and the paper's scale (agents that failed)
    return (f"**Not following at this size**: {names}. With this run's training these models have not learnt "
            "to follow their leader on every driver, so their means speak of failed agents rather than of the "
            "model's fit (the medians beside them show how many drivers followed). After a small profile's few "
            "episodes that is expected; at the paper's scale (`make reproduce`, docs/results-synthetic.md) it is "
            "the model's own result.")


def headline_md(results: dict) -> str:
    comp = results.get("comparison") or {}
    ci = comp.get("ci") or {}
    pooled = comp.get("unit") == "period"
    lines = ["| Model | intra spacing RMSPE | intra speed RMSPE | inter spacing RMSPE | inter speed RMSPE | "
             "collisions (intra, every seed) | fit time, job-seconds |", "|---|---|---|---|---|---|---|"]

    def cell(name, r, level, metric):
        got = ci.get(name, {}).get(f"{level}_{metric}")
        if pooled and level == "intra":  # one driver: the pooled value (over seeds: mean [lowest, highest]),
            # and the interval over periods beside it
            per = ci.get(name, {}).get("period_spacing_rmspe") if metric == "spacing_rmspe" else None
            return _spread(S.pooled_values(r, metric), 3) + (f"; per period {_ci(per, median=True)}" if per else "")
        if got:
            text = _ci(got, median=True)
            draws = (r.get(f"{level}_mean", {}).get(metric) or {}).get("draws") if level == "intra" else None
            if draws and len(draws) > 1:  # a noisy reference row: its noise draws' spread
                text += f"; draws {_f(min(draws))}–{_f(max(draws))}"
            return text
        d = r.get(f"{level}_mean", {}).get(metric)
        return f"{_f(d.get('mean'))} ± {_f(d.get('std'))}" if d else "–"

    bad = not_following(results)
    for m, r in results["models"].items():
        coll, n = S.intra_collisions(r)
        name = f"{F.label(m)} (not following at this size)" if m in bad else F.label(m)
        lines.append(f"| {name} | {cell(m, r, 'intra', 'spacing_rmspe')} | {cell(m, r, 'intra', 'speed_rmspe')} | "
                     f"{cell(m, r, 'inter', 'spacing_rmspe')} | {cell(m, r, 'inter', 'speed_rmspe')} | "
                     f"{coll}/{n} | {r['fit_seconds']:.0f} |")
    for f, r in (results.get("floors") or {}).items():
        _, coll, n = S.pooled_mse_collisions(list(r.get("intra", {}).values()))
        lines.append(f"| _reference: {r['label']}_ | {cell(f, r, 'intra', 'spacing_rmspe')} | "
                     f"{cell(f, r, 'intra', 'speed_rmspe')} | {cell(f, r, 'inter', 'spacing_rmspe')} | "
                     f"{cell(f, r, 'inter', 'speed_rmspe')} | {coll}/{n} | – |")
    note = not_following_md(results, bad)
    return "\n".join(lines + ([ "", note] if note else []) + references_md(results))


def references_md(results: dict) -> list[str]:
    """What each reference row is, one line each (the rows are yardsticks, not models)."""
    floors = results.get("floors") or {}
    if not floors:
        return []
    return ["", "Reference rows (rolled out by the same simulator on the replayed leaders; none is a proven lower "
            "bound on a model's error):", "", *[f"- _{r['label']}_: {r.get('what', '')}" for r in floors.values()]]


def bounds_md(results: dict) -> str:
    """Calibrated parameters that ended at a bound of their search box (IDM), one line per driver
    and parameter, over every seed's fit."""
    lines = []
    for m, r in results["models"].items():
        for driver, per_seed in S.at_bounds(r).items():
            hits: dict[tuple[str, str], list[dict]] = {}
            for seed_hits in per_seed:
                for b in seed_hits:
                    hits.setdefault((b["param"], b["bound"]), []).append(b)
            for (param, bound), bs in hits.items():
                if len(per_seed) == 1:
                    lines.append(f"- {F.label(m)}, driver {driver}: {param} = {bs[0]['value']:.4g} at its {bound} "
                                 f"bound {bs[0]['limit']:g}")
                else:
                    values = ", ".join(f"{b['value']:.4g}" for b in bs)
                    lines.append(f"- {F.label(m)}, driver {driver}: {param} at its {bound} bound {bs[0]['limit']:g} "
                                 f"in {len(bs)} of {len(per_seed)} seeds ({values})")
    if not lines:
        return ""
    return "\n".join(["Parameters the calibration left at a bound of their search box (within 1 % of the range by "
                      "default, `model.bound_margin`); the data may want a value outside it (`model.lower`, "
                      "`model.upper`):", "", *lines])


def collisions_md(results: dict) -> str:
    """Validation periods that ended in a collision, intra- and inter-driver, over every seed."""
    lines = ["Validation periods in which the simulated spacing reached 0, summed over every seed's models (a kind "
             "without a seed, Loess, once).", "", "| Model | intra-driver | inter-driver |", "|---|---|---|"]
    for m, r in results["models"].items():
        intra, inter = S.intra_collisions(r), S.inter_collisions(r)
        lines.append(f"| {F.label(m)} | {intra[0]}/{intra[1]} | {f'{inter[0]}/{inter[1]}' if inter else '–'} |")
    return "\n".join(lines)


def _spread(values: list, digits: int) -> str:
    """One value, or the mean over seeds with the lowest and highest seed."""
    got = S.spread(values)
    if got is None:
        return "–"
    mean, low, high = got
    return _f(mean, digits) if len(values) == 1 else f"{_f(mean, digits)} [{_f(low, digits)}, {_f(high, digits)}]"


def real_data_md(results: dict) -> str:
    """Spacing MSE (m^2) and collisions per thousand events, the figures car-following benchmarks
    report, with FollowNet's published NGSIM numbers as a labelled reference."""
    rows, several = [], False
    for m, r in results["models"].items():
        distinct = S.distinct_seeds(r)
        mses, per_ks, counts = [], [], []
        for seed_result in distinct:
            mse, coll, periods = S.pooled_mse_collisions(list((seed_result.get("intra") or {}).values()))
            mses.append(mse)
            per_ks.append(1000.0 * coll / periods if periods else None)
            counts.append(f"{coll}/{periods}")
        several |= len(distinct) > 1
        rows.append(f"| {F.label(m)} | {_spread(mses, 2)} | {_spread(per_ks, 2)} | {', '.join(counts)} |")
    seeds_note = (" With several seeds each cell is the mean over the seeds [lowest, highest seed], and the "
                  "collision counts are listed per seed (a kind without a seed, Loess, once)." if several else "")
    ref = [f"| {name} | {mse:.2f} | {coll:.2f} |" for name, (mse, coll) in FOLLOWNET_NGSIM.items()]
    return "\n".join([
        "Spacing MSE is the per-sample mean of the squared spacing error over every validation sample of every "
        "event pooled (as FollowNet computes its test MSE); collisions per thousand validation events count the "
        f"events in which the simulated spacing reached 0.{seeds_note}", "",
        "| Model (this run) | spacing MSE, m² | collisions per 1000 events | collisions |", "|---|---|---|---|", *rows, "",
        "Reference, not a like-for-like comparison: FollowNet's published NGSIM test results (Chen et al., "
        "Sci. Data 10:828, 2023). Their calibration (training) split is larger than the calibration events "
        "used here (with the TransFollower files: the `val` events, FollowNet's train split being unavailable; "
        "with NGSIM I-80: 100 pairs), and their events are extracted and simulated by their own code.", "",
        "| Model (FollowNet, NGSIM) | spacing MSE, m² | collisions per 1000 events |", "|---|---|---|", *ref])


def _names(results: dict) -> dict[str, str]:
    return {**{m: F.label(m) for m in results["models"]},
            **{f: r["label"] for f, r in (results.get("floors") or {}).items()}}


def _pair_row(r: dict, names: dict[str, str], unit: str, pooled: bool) -> str:
    a, b = names.get(r["a"], r["a"]), names.get(r["b"], r["b"])
    note = ""
    if r.get("direction_differs"):
        head = "pooled value" if pooled else "headline mean"
        lower = a if r["headline_difference"] < 0 else b
        note = (f" **The {head} and the per-{unit} test point opposite ways**: {head} difference "
                f"{_f(r['headline_difference'], 4)} ({lower} lower).")
    # per driver, the headline's mean difference is the per-driver mean difference: shown once
    headline = f" {_f(r.get('headline_difference'), 4)} |" if pooled else ""
    return (f"| {a} vs {b} | {r['n']} ({r['nonzero']}) | {_f(r.get('mean_difference'), 4)} | "
            f"{_f(r['median_difference'], 4)} |{headline} {_f(r['statistic'], 1)} | "
            f"{_f(r['p'], 4)} | {_f(r['p_holm'], 4)} | {r['verdict']}{note} |")


#: A reference cell's verdict, for the model (its error lower / higher than the reference's).
SHORT = {"better": "lower", "worse": "higher", "not distinguishable": "n.d."}


def references_table_md(results: dict) -> list[str]:
    """Every model against each reference row, one line per model: the verdict for the model, the
    median difference per unit and the unadjusted p (tested alone, outside the Holm family)."""
    comp = results.get("comparison") or {}
    refs = comp.get("paired_references") or []
    if not refs:
        return []
    unit = comp.get("unit", "driver")
    floors = results.get("floors") or {}
    cols = [f for f in floors if any(r["b"] == f for r in refs)]
    cell = {(r["a"], r["b"]): r for r in refs}
    head = "pooled value" if unit == "period" else "headline mean"
    lines = ["", "Every model against each reference row, paired over " + unit + "s (tested alone, outside the Holm "
             "family: the reference rows are yardsticks, not claims about models). Cell: the model's error lower / "
             f"higher than the reference's, or n.d. (not distinguishable at 5 %, unadjusted p), with the median "
             f"difference per {unit} (model minus reference) and p; † where the {head}s point the other way.", "",
             "| Model | " + " | ".join(f"vs {floors[f]['label']}" for f in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for m in dict.fromkeys(r["a"] for r in refs):
        cells = []
        for f in cols:
            r = cell.get((m, f))
            cells.append("–" if r is None else f"{SHORT[r['verdict']]} ({_f(r['median_difference'], 3)}, p "
                         f"{_f(r['p'], 3)}){' †' if r.get('direction_differs') else ''}")
        lines.append(f"| {F.label(m)} | " + " | ".join(cells) + " |")
    return lines


def paired_md(results: dict, key: str = "paired", what: str = "spacing") -> str:
    """Every pair of models, Wilcoxon signed-rank over the paired unit, Holm over all pairs; then
    every model against each reference row, tested alone."""
    comp = results.get("comparison") or {}
    rows = comp.get(key) or []
    if not rows:
        return "_No paired comparison: needs at least two models._"
    unit = comp.get("unit", "driver")
    pooled = unit == "period"
    names = _names(results)
    how = ("seeds averaged per driver; " if unit == "driver" else
           "each seed rolled out and scored per period, seeds averaged per period; ")
    lines = [f"Every pair of models, paired over {unit}s on the validation {what} RMSPE ({how}Wilcoxon signed-rank, "
             f"two-sided, zero differences dropped; Holm's correction over all {len(rows)} pairs). Differences are A "
             f"minus B, the mean and median over the paired {unit}s (the test's unit)"
             + (", and the difference of the pooled values printed in the headline (the RMSPE pooled over all "
                "periods, where long periods weigh more: it can rank a pair otherwise than the per-period test, and "
                "the row says so)" if pooled else
                "; the mean difference is the difference of the headline's means (a row says so where the test's "
                "direction is the other)")
             + ". Verdict for A at 5 % (Holm-adjusted): better = A's error lower.", "",
             f"| Pair (A vs B) | {unit}s (non-zero) | mean difference per {unit} | median difference | "
             + ("pooled value difference | " if pooled else "")
             + "Wilcoxon statistic | p | Holm-adjusted p | verdict for A |",
             "|---" * (9 if pooled else 8) + "|"]
    lines += [_pair_row(r, names, unit, pooled) for r in rows]
    small = [r for r in rows if 0 < r["nonzero"] < 6]
    if small:
        lines += ["", f"With {min(r['nonzero'] for r in small)} non-zero differences the smallest possible two-sided "
                  f"p is {2 / 2 ** min(r['nonzero'] for r in small):.3f}: no pair can be separated at 5 % on so few "
                  f"{unit}s."]
    lines += _holm_floor_note(rows, unit)
    if key == "paired":
        lines += references_table_md(results)
    return "\n".join(lines)


def _holm_floor(rows: list[dict]) -> tuple[float, int, int] | None:
    """The smallest Holm-adjusted p the design allows, with the family size m and the most non-zero
    paired differences n: the smallest two-sided Wilcoxon p on n differences is 2 / 2**n (every
    difference of one sign), and Holm multiplies the smallest p of m rows by m. None: fewer than
    two model rows (nothing to correct)."""
    family = [r for r in rows if not r.get("reference_row") and r.get("p") is not None and np.isfinite(r["p"])]
    if len(family) < 2:
        return None
    m, n = len(family), max(r["nonzero"] for r in family)
    return min(1.0, m * 2 / 2 ** n), m, n


def _holm_floor_note(rows: list[dict], unit: str, alpha: float = 0.05) -> list[str]:
    """Says so when the design cannot separate any model pair."""
    got = _holm_floor(rows)
    if got is None or got[0] < alpha:
        return []
    floor, m, n = got
    need = int(np.floor(np.log2(2 * m / alpha))) + 1
    return ["", f"**No model pair can be separated at 5 % by this design:** with at most {n} non-zero paired "
            f"differences the smallest possible two-sided p is 2/2^{n} = {2 / 2 ** n:.4f}, and Holm's correction over "
            f"{m} pairs makes the smallest possible adjusted p {floor:.3f}. Every verdict here is therefore "
            f"'not distinguishable' whatever the errors; separating a pair needs at least {need} {unit}s."]


def table4_md(t4: dict | None, t4_ci: dict | None = None, ran: bool = True) -> str:
    if not ran:
        return "_Not available: DDPGvRT, the model of the paper's Table 4, did not run (`models=[...]`)._"
    if not t4:
        return "_Not available: needs at least two drivers of each style._"
    lines = ["Mean [95 % CI over calibration drivers of the row's style] of each calibration driver's error on "
             "the other drivers of the column's style.", "",
             "| Calibration \\ validation | aggressive | conservative |", "|---|---|---|"]
    for a in ("aggressive", "conservative"):
        cells = [_ci((t4_ci or {}).get(a, {}).get(b), 4) if t4_ci else _f(t4[a][b], 4)
                 for b in ("aggressive", "conservative")]
        lines.append(f"| {a} | {cells[0]} | {cells[1]} |")
    paper = "; ".join(f"{a} -> {b} {PAPER_TABLE4[a][b]:.4f}" for a in PAPER_TABLE4 for b in PAPER_TABLE4[a])
    lines += ["", f"_Aside, not a comparison (other drivers, other data): the paper's Table 4 on the Shanghai "
              f"drivers reads {paper}._"]
    return "\n".join(lines)


#: Whether a DDPG selection rule's choice depends on the validation periods.
RULE_NOTES = {"honest": "no: the selection slice of the calibration periods, not trained on",
              "paper": "**yes: looks at the validation periods**",
              "calibration": "no: in-sample, the training periods themselves", "last": "no: the final episode"}


def _rule_ci(vals: list[dict], key: str) -> dict:
    """Mean [CI] over drivers of one rule's per-driver validation errors, each averaged over seeds."""
    drivers = sorted({d for v in vals for d in (v.get("drivers") or {})})
    if not drivers:  # written before per-driver numbers were kept: the mean alone
        return {"mean": float(np.mean([v[key] for v in vals]))}
    per_driver = [np.nanmean([v["drivers"][d][key] for v in vals if d in v.get("drivers", {})]) for d in drivers]
    return mean_ci(per_driver)


def selection_md(results: dict) -> str:
    """Every DDPG model-selection rule (NOTES item 3) computed from the same runs, per model: the
    validation error of the episode each rule picks, mean over drivers and then over seeds; the
    paper's rule, which looks at the validation periods, in a table of its own."""
    rows: dict[bool, list[str]] = {False: [], True: []}  # by: does the rule look at validation data?
    pooled = False
    for m, r in results["models"].items():
        seeds = r.get("per_seed") or {"-": {"selection": r.get("selection")}}
        per_seed = [v.get("selection") or {} for v in seeds.values()]
        for rule in dict.fromkeys(rule for sel in per_seed for rule in sel):
            vals = [sel[rule] for sel in per_seed if rule in sel]
            episode = float(np.mean([v["episode"] for v in vals]))
            one_driver = len({d for v in vals for d in (v.get("drivers") or {})}) == 1
            pooled |= one_driver
            # one driver: no interval over drivers; the seeds' spread instead
            cells = [_spread([v[k] for v in vals], 3) if one_driver else _ci(_rule_ci(vals, k))
                     for k in ("spacing_rmspe", "speed_rmspe")]
            kept = " (kept)" if vals[0].get("kept") else ""
            rows[rule == "paper"].append(
                f"| {F.label(m)} | {rule}{kept} | {RULE_NOTES.get(rule, '')} | {cells[0]} | "
                f"{cells[1]} | {_f(episode, 1)} | {len(vals)} |")
    if not rows[False] and not rows[True]:
        return "_No DDPG selection data._"
    holdout = results.get("selection_holdout")
    share = f"{holdout:.0%} of" if holdout is not None else "a slice of"
    spread = ("the pooled driver's; with several seeds, the mean over the seeds [lowest, highest seed]" if pooled
              else "mean [95 % bootstrap CI] over drivers, each averaged over the seeds")
    head = ["| Model | selection rule | chooses by validation data? | intra spacing RMSPE | intra speed RMSPE | "
            "mean episode kept | seeds |", "|---|---|---|---|---|---|---|"]
    return "\n".join([
        f"Every model that selects or stops early (DDPG's episode, NNa's and RNN's early stopping, IDM's best of "
        f"several GA runs) chooses on the same held-out slice: the last {share} each driver's calibration periods, "
        "not trained on; the validation periods never influence these choices. The headline, Figures 7 and 9, "
        "Table 4 and the adaptivity experiment use the DDPG episode the kept rule picks. Rows: the validation "
        f"error ({spread}) of the episode each rule picks, all from the same training "
        "runs; `calibration` is the in-sample training error.", "", *head, *rows[False], "",
        "### The paper's selection rule: looks at the validation data", "",
        "The episode with the smallest calibration + validation spacing RMSPE, as printed: the validation "
        "periods choose the model, so these validation errors are optimistic and not comparable with the "
        "headline or with the other models.", "", *head, *rows[True]])


def _verdict_sentence(rows: list[dict], what: str, unit: str, model: str = "ddpg_vrt") -> str | None:
    """The paper's claim that ``model`` is the most accurate, from its pairs in the whole family
    (every pair of models, Holm over all of them)."""
    family = [r for r in rows if not r.get("reference_row")]
    mine = [U.from_side(r, model) for r in family if model in (r["a"], r["b"])]
    if not mine:
        return None
    name = F.label(model)
    got = _holm_floor(family)
    if got is not None and got[0] >= 0.05:
        return (f"**Not testable at this size**: no paired test over {got[2]} {unit}s with Holm's correction over "
                f"{got[1]} pairs can reach 5 % (smallest possible adjusted p {got[0]:.3f}), so this run cannot say "
                f"whether {name}'s intra-driver validation {what} error is lower than the others'; the means and "
                "intervals in the headline are descriptive only.")
    groups = {v: [F.label(r["b"]) for r in mine if r["verdict"] == v]
              for v in ("better", "not distinguishable", "worse")}
    parts = []
    if groups["better"]:
        parts.append(f"lower than that of {', '.join(groups['better'])}")
    if groups["not distinguishable"]:
        parts.append(f"comparable to that of {', '.join(groups['not distinguishable'])} (the paired test cannot "
                     "separate them)")
    if groups["worse"]:
        parts.append(f"higher than that of {', '.join(groups['worse'])}")
    tag = ("**Supported**" if len(groups["better"]) == len(mine) else
           "**Not supported**" if not groups["better"] else "**Partly supported**")
    return (f"{tag}: {name}'s intra-driver validation {what} error is {'; '.join(parts)} "
            f"(Wilcoxon signed-rank over {unit}s, Holm-corrected over all {len(family)} pairs of models, 5 %).")


def _reference_sentence(results: dict) -> str | None:
    """What the generator's law scores, noise off and noisy, as a reference (not a bound)."""
    floors = results.get("floors") or {}
    ci = (results.get("comparison") or {}).get("ci") or {}
    if "oracle_noise_free" not in floors:
        return None

    def score(name):
        c = (ci.get(name) or {}).get("intra_spacing_rmspe") or {"mean": floors[name]["intra_mean"]["spacing_rmspe"]["mean"]}
        draws = floors[name]["intra_mean"]["spacing_rmspe"].get("draws")
        return _ci(c) + (f" ({len(draws)} noise draws {_f(min(draws))}–{_f(max(draws))})" if draws else "")

    return (f"Reference: the generator's law with its noise off scores {score('oracle_noise_free')} validation "
            f"spacing RMSPE, the noisy law that generated the data {score('oracle')}; without the reaction delay, "
            f"noise off {score('memoryless_oracle_noise_free')}, noisy {score('memoryless_oracle')}. The noise-off law "
            "is the expected-best predictor available, not a proven lower bound: a model can come below it on some "
            "drivers, and below a noisy draw more easily (the paired tests against each reference row are above).")


def conclusions(results: dict) -> list[str]:
    """Which of the paper's claims this run supports, from the paired tests (not from comparing means)."""
    out = []
    models = results["models"]
    comp = results.get("comparison") or {}
    unit = comp.get("unit", "driver")

    def intra(m, k="spacing_rmspe"):
        return models[m]["intra_mean"][k]["mean"] if m in models else np.nan

    if "ddpg_vrt" in models:
        for rows, what in ((comp.get("paired") or [], "spacing"), (comp.get("paired_speed") or [], "speed")):
            line = _verdict_sentence(rows, what, unit)
            if line:
                out.append(line)
        reference = _reference_sentence(results)
        if reference:
            out.append(reference)
        # the headline's means (seeds averaged per driver), not the first seed's
        ci = (comp.get("ci") or {}).get("ddpg_vrt") or {}
        sp = (ci.get("intra_spacing_rmspe") or {}).get("mean", intra("ddpg_vrt"))
        sv = (ci.get("intra_speed_rmspe") or {}).get("mean", intra("ddpg_vrt", "speed_rmspe"))
        out.append(f"_Aside, not a comparison (other drivers, other data): the paper reports 18 % spacing and 5 % speed "
                   f"error for DDPGvRT on the Shanghai drivers; this run's means are {100 * sp:.1f} % and "
                   f"{100 * sv:.1f} %._")
    iv = comp.get("inter_vs_intra") or []
    if iv:
        higher = [r for r in iv if r["verdict"] == "better"]  # intra lower than inter
        if len(higher) == len(iv):
            out.append("**Supported**: inter-driver spacing errors exceed intra-driver errors for every model "
                       "(paired over calibration drivers, Holm-corrected).")
        else:
            rest = [F.label(r["model"]) for r in iv if r["verdict"] != "better"]
            out.append(f"**{'Partly supported' if higher else 'Not supported'}**: inter-driver spacing errors exceed "
                       f"intra-driver errors, by the paired test over calibration drivers, for {len(higher)} of {len(iv)} "
                       f"models (not separable or reversed for {', '.join(rest)}).")
    t4 = (comp.get("table4") or {}).get("test")
    if t4:
        tag = "**Supported**" if t4["verdict"] == "better" else "**Not supported**"
        out.append(f"{tag}: models generalise better to drivers of the calibration driver's own style (Table 4; "
                   f"own minus other style, paired over calibration drivers: median {_f(t4['median_difference'], 4)}, "
                   f"p {_f(t4['p'], 3)}, {t4['verdict']}).")
    for key, row in (comp.get("variants") or {}).items():
        rt, base = key.split("_vs_")
        tag = "**Supported**" if row["verdict"] == "worse" else "**Not supported**"
        how = {"worse": "less accurate", "better": "more accurate", "not distinguishable": "comparable"}[row["verdict"]]
        out.append(f"{tag}: {F.label(rt)} is less accurate on spacing than {F.label(base)}, the paper's reason for "
                   f"leaving it out of Table 3 (this run: {how}, median difference {_f(row['median_difference'], 4)}, "
                   f"p {_f(row['p'], 3)}).")
    adapt = results.get("adaptivity")
    if adapt and adapt.get("runs"):
        others = [r for r in adapt["runs"] if r["source"] != r["target"]]
        improved = [r for r in others if r["spacing_rmspe"][-1] < r["spacing_rmspe"][0]]
        out.append(f"{'**Supported**' if len(improved) == len(others) else '**Partly supported**'}: retraining "
                   f"on a new driver lowered the spacing error on that driver in {len(improved)} of {len(others)} "
                   "cases (Figure 10).")
    return out


def write_report(results: dict, ds: Dataset, out: Path, cfg, figures: bool = True) -> Path:
    out = Path(out)
    figs = make_figures(results, ds, out, cfg) if figures else results.get("figures", {})
    results["figures"] = figs
    d = results["data"]
    lines = [
        f"# Reproduction of Zhu, Wang & Wang (2018): profile `{results['profile']}`",
        "",
        *([what_ran_md(results["ran"]), ""] if results.get("ran") else []),
        f"Profile description (as written for `{results['profile']}`; where it and the line above differ, the line "
        f"above is what ran): {results['description']}" if results.get("ran") else f"{results['description']}",
        "",
        f"Data: **{d['name']}** (`{d['source']}`): {d['n_drivers']} drivers, {d['n_periods']} periods, "
        f"{d['minutes']:.0f} minutes. Every model is calibrated per driver on its calibration periods and "
        "rolled out by the same Eq. 3 simulator; errors are pooled RMSPE (Eq. 5, 6).",
        "",
        *([("Protocol for data without repeated drivers: every period is pooled into one driver, calibrated on "
             "the calibration split (NGSIM I-80: the manifest's train pairs; TransFollower: val_NGSIM.npy) and "
             "validated on the rest. Inter-driver validation, Table 4, driving styles and adaptivity need several "
             "drivers and are skipped."), ""] if d["n_drivers"] == 1 else []),
        "## Headline: validation errors (Figure 7)",
        "",
        "Intra-driver: each driver's model on its own held-out periods; inter-driver: on all periods of every "
        "other driver. " + _interval_note(results) + " Reference rows: zero acceleration, and on synthetic data "
        "the generator's own law with each driver's true parameters, noise off and noisy (mean over seeded noise "
        "draws), with and without its reaction delay, rolled out by the same simulator (each listed below the table).",
        "",
        headline_md(results),
        "",
        "## Paired comparisons: every pair of models",
        "",
        paired_md(results),
        "",
    ]
    if (results.get("comparison") or {}).get("paired_speed"):
        lines += ["### The same on speed", "", paired_md(results, "paired_speed", "speed"), ""]
    at_bounds = bounds_md(results)
    if at_bounds:
        lines += [at_bounds, ""]
    if d["name"] != "synthetic":
        lines += ["## Spacing MSE and collisions (the car-following benchmarks' figures)", "", real_data_md(results), ""]
    if "fig7" in figs:
        lines += [f"![Figure 7]({figs['fig7']})", ""]
        note = not_following_md(results)
        if note:
            lines += ["_Figure 7: " + note.replace("**", "") + "_", ""]
    lines += ["## The paper's claims", "", claims_md(results), ""]
    beyond = beyond_paper_md(results)
    if beyond:
        lines += ["## Beyond the paper: learners against calibrated IDM", "", beyond, ""]
    lines += ["## What this run supports", ""]
    lines += [f"- {c}" for c in conclusions(results)]
    data_caveat = ("the synthetic drivers are generated by a delayed, noisy Gipps-type process (docs/data.md), "
                   "not the Shanghai drivers" if d["name"] == "synthetic" else
                   f"the data ({d['name']}) are not the paper's Shanghai drivers")
    lines += [
        f"- Caveats: {data_caveat}; every model is selected on a held-out slice of its calibration periods, "
        "never on validation data; the paper's DDPG selection rule, which looks at the validation periods "
        "(NOTES item 3), is shown in its own table below.",
        "",
        "## Table 1: descriptive statistics",
        "",
        table1_md(results["table1"]),
        "",
    ]
    if results.get("ari") is not None:
        lines += [f"k-means styles agree with the generator's true styles: adjusted Rand index {results['ari']:.2f}.", ""]
    if "fig3" in figs:
        lines += [f"![Figure 3]({figs['fig3']})", ""]
    lines += ["## Model selection, and the paper's rule (looks at validation data; NOTES item 3)", "",
              selection_md(results), ""]
    if "fig6" in figs:
        lines += ["## Figure 6: training curves", "", f"![Figure 6]({figs['fig6']})", ""]
    elif not any(_episodic(r) for r in results["models"].values()):
        lines += ["## Figure 6: training curves", "", "_Not drawn: no DDPG model ran._", ""]
    if "fig8" in figs:
        lines += ["## Figure 8: a stable and a dynamic validation period", "", f"![Figure 8]({figs['fig8']})", ""]
    lines += ["## Figure 9: inter-driver matrices", ""]
    for k in ("fig9_spacing", "fig9_speed"):
        if k in figs:
            lines += [f"![{k}]({figs[k]})", ""]
    lines += ["## Table 4: DDPGvRT inter-driver spacing error by driving style", "",
              table4_md(results["models"].get("ddpg_vrt", {}).get("table4"),
                        (results.get("comparison") or {}).get("table4"), "ddpg_vrt" in results["models"]), ""]
    lines += ["## Adaptivity (section 6.3, Figure 10)", ""]
    if "fig10" in figs:
        lines += [f"![Figure 10]({figs['fig10']})", ""]
    else:
        lines += [f"_Not run: needs the {F.label(cfg.adaptivity.model)} models and at least three drivers._", ""]
    lines += ["## Collisions", "", collisions_md(results)]
    lines += ["", "## Wall time per stage", ""]
    timings, every = results.get("timings") or {}, results.get("timings_all_invocations")
    if every and every["invocations"] > 1:
        cut = every["interrupted"]
        why = (f"earlier ones were cut short during: {', '.join(cut)}" if cut else
               "the earlier ones ran to the end, and this one reused their results")
        lines += [f"This output folder was produced by {every['invocations']} invocations of the pipeline ({why}). "
                  "Stages reused from earlier invocations take little time in later ones; the sum is what the "
                  "run cost, including any work an interruption lost. Each invocation: `stages/timings.json`.",
                  "", "| Stage | this invocation, s | all invocations, s |", "|---|---|---|"]
        for k, v in every["stages"].items():
            lines.append(f"| {k} | {timings.get(k, 0.0):.0f} | {v:.0f} |")
    else:
        lines += ["| Stage | seconds |", "|---|---|"]
        for k, v in timings.items():
            lines.append(f"| {k} | {v:.0f} |")
    lines += ["", "## Configuration and versions", "", "```json", json.dumps(results["versions"], indent=1), "```", "",
              "<details><summary>Resolved configuration</summary>", "", "```yaml",
              OmegaConf.to_yaml(OmegaConf.create(results["config"])), "```", "</details>", "",
              f"TensorBoard: `tensorboard --logdir {out / 'runs'}`. Every number above is in `results.json`.", ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    return path
