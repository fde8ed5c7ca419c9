"""REPORT.md: every table and figure, the paper's numbers beside ours, and what they support."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from ..data.dataset import Dataset
from ..models import load_checkpoint
from . import figures as F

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


def make_figures(results: dict, ds: Dataset, out: Path, cfg) -> dict[str, str]:
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    made = {"fig3": fig_dir / "fig3_speed_gap.png"}
    made["fig7"] = F.fig7_errors(results, fig_dir / "fig7_validation_errors.png")
    made["fig9_spacing"] = F.fig9_matrices(results, "spacing_rmspe", fig_dir / "fig9_inter_driver_spacing.png")
    made["fig9_speed"] = F.fig9_matrices(results, "speed_rmspe", fig_dir / "fig9_inter_driver_speed.png")
    driver = ds.drivers[0]
    made["fig8"] = F.fig8_trajectories(results, ds, driver, list(cfg.figure8_models), fig_dir / "fig8_trajectories.png")
    payload = training_payload(results, cfg.figure6_model, driver)
    made["fig6"] = F.fig6_training(payload, driver, cfg.figure6_model, fig_dir / "fig6_training_curves.png")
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


def headline_md(results: dict) -> str:
    lines = ["| Model | intra spacing RMSPE | intra speed RMSPE | inter spacing RMSPE | inter speed RMSPE | "
             "collisions (intra) | fit time, job-seconds |", "|---|---|---|---|---|---|---|"]
    for m, r in results["models"].items():
        im, xm = r.get("intra_mean", {}), r.get("inter_mean", {})

        def cell(d, k):
            return f"{_f(d.get(k, {}).get('mean'))} ± {_f(d.get(k, {}).get('std'))}" if d.get(k) else "–"

        c = r["collisions"]
        lines.append(f"| {F.label(m)} | {cell(im, 'spacing_rmspe')} | {cell(im, 'speed_rmspe')} | "
                     f"{cell(xm, 'spacing_rmspe')} | {cell(xm, 'speed_rmspe')} | "
                     f"{c['validation']}/{c['validation_periods']} | {r['fit_seconds']:.0f} |")
    return "\n".join(lines)


def bounds_md(results: dict) -> str:
    """Calibrated parameters that ended at a bound of their search box (IDM), one line each."""
    lines = []
    for m, r in results["models"].items():
        for driver, diag in sorted((r.get("diagnostics") or {}).items()):
            for b in diag.get("at_bounds", []):
                lines.append(f"- {F.label(m)}, driver {driver}: {b['param']} = {b['value']:.4g} at its {b['bound']} "
                             f"bound {b['limit']:g}")
    if not lines:
        return ""
    return "\n".join(["Parameters the calibration left at a bound of their search box (within 1 % of the range by "
                      "default, `model.bound_margin`); the data may want a value outside it (`model.lower`, "
                      "`model.upper`):", "", *lines])


def real_data_md(results: dict) -> str:
    """Spacing MSE (m^2) and collisions per thousand events, the figures car-following benchmarks
    report, with FollowNet's published NGSIM numbers as a labelled reference."""
    rows = []
    for m, r in results["models"].items():
        intra = list(r.get("intra", {}).values())
        samples = [s.get("samples") for s in intra]
        if intra and all(samples):  # pooled over every validation sample of every driver
            mse = sum(s["spacing_mse"] * n for s, n in zip(intra, samples)) / sum(samples)
        else:
            mse = intra[0]["spacing_mse"] if len(intra) == 1 else None
        c = r["collisions"]
        per_k = 1000.0 * c["validation"] / c["validation_periods"] if c["validation_periods"] else None
        rows.append(f"| {F.label(m)} | {_f(mse, 2)} | {_f(per_k, 2)} | {c['validation']}/{c['validation_periods']} |")
    ref = [f"| {name} | {mse:.2f} | {coll:.2f} |" for name, (mse, coll) in FOLLOWNET_NGSIM.items()]
    return "\n".join([
        "Spacing MSE is the per-sample mean of the squared spacing error over every validation sample of every "
        "event pooled (as FollowNet computes its test MSE); collisions per thousand validation events count the "
        "events in which the simulated spacing reached 0.", "",
        "| Model (this run) | spacing MSE, m² | collisions per 1000 events | collisions |", "|---|---|---|---|", *rows, "",
        "Reference, not a like-for-like comparison: FollowNet's published NGSIM test results (Chen et al., "
        "Sci. Data 10:828, 2023). Their calibration (training) split is larger than the calibration events "
        "used here (with the TransFollower files: the `val` events, FollowNet's train split being unavailable; "
        "with NGSIM I-80: 100 pairs), and their events are extracted and simulated by their own code.", "",
        "| Model (FollowNet, NGSIM) | spacing MSE, m² | collisions per 1000 events |", "|---|---|---|", *ref])


def table4_md(t4: dict | None) -> str:
    if not t4:
        return "_Not available: needs at least two drivers of each style._"
    lines = ["| Calibration \\ validation | aggressive (ours) | aggressive (paper) | conservative (ours) | "
             "conservative (paper) |", "|---|---|---|---|---|"]
    for a in ("aggressive", "conservative"):
        lines.append(f"| {a} | {_f(t4[a]['aggressive'], 4)} | {PAPER_TABLE4[a]['aggressive']:.4f} | "
                     f"{_f(t4[a]['conservative'], 4)} | {PAPER_TABLE4[a]['conservative']:.4f} |")
    return "\n".join(lines)


#: Whether a DDPG selection rule's choice depends on the validation periods.
RULE_NOTES = {"honest": "no: the selection slice of the calibration periods, not trained on",
              "paper": "**yes: looks at the validation periods**",
              "calibration": "no: in-sample, the training periods themselves", "last": "no: the final episode"}


def selection_md(results: dict) -> str:
    """Every DDPG model-selection rule (NOTES item 3) computed from the same runs, per model: the
    validation error of the episode each rule picks, mean over drivers and then over seeds; the
    paper's rule, which looks at the validation periods, in a table of its own."""
    rows: dict[bool, list[str]] = {False: [], True: []}  # by: does the rule look at validation data?
    for m, r in results["models"].items():
        seeds = r.get("per_seed") or {"-": {"selection": r.get("selection")}}
        per_seed = [v.get("selection") or {} for v in seeds.values()]
        for rule in dict.fromkeys(rule for sel in per_seed for rule in sel):
            vals = [sel[rule] for sel in per_seed if rule in sel]
            mean = {k: float(np.mean([v[k] for v in vals])) for k in ("spacing_rmspe", "speed_rmspe", "episode")}
            kept = " (kept)" if vals[0].get("kept") else ""
            rows[rule == "paper"].append(
                f"| {F.label(m)} | {rule}{kept} | {RULE_NOTES.get(rule, '')} | {_f(mean['spacing_rmspe'])} | "
                f"{_f(mean['speed_rmspe'])} | {_f(mean['episode'], 1)} | {len(vals)} |")
    if not rows[False] and not rows[True]:
        return "_No DDPG selection data._"
    holdout = results.get("selection_holdout")
    share = f"{holdout:.0%} of" if holdout is not None else "a slice of"
    head = ["| Model | selection rule | chooses by validation data? | intra spacing RMSPE | intra speed RMSPE | "
            "mean episode kept | seeds |", "|---|---|---|---|---|---|---|"]
    return "\n".join([
        f"Every model that selects or stops early (DDPG's episode, NNa's and RNN's early stopping, IDM's best of "
        f"several GA runs) chooses on the same held-out slice: the last {share} each driver's calibration periods, "
        "not trained on; the validation periods never influence these choices. The headline, Figures 7 and 9, "
        "Table 4 and the adaptivity experiment use the DDPG episode the kept rule picks. Rows: the validation "
        "error (mean over drivers, then over seeds) of the episode each rule picks, all from the same training "
        "runs; `calibration` is the in-sample training error.", "", *head, *rows[False], "",
        "### The paper's selection rule: looks at the validation data", "",
        "The episode with the smallest calibration + validation spacing RMSPE, as printed: the validation "
        "periods choose the model, so these validation errors are optimistic and not comparable with the "
        "headline or with the other models.", "", *head, *rows[True]])


def conclusions(results: dict) -> list[str]:
    """Which of the paper's claims this run supports, stated from the numbers alone."""
    out = []
    models = results["models"]

    def intra(m, k="spacing_rmspe"):
        return models[m]["intra_mean"][k]["mean"] if m in models else np.nan

    if "ddpg_vrt" in models:
        for k, what in (("spacing_rmspe", "spacing"), ("speed_rmspe", "speed")):
            best = min(models, key=lambda m: intra(m, k) if np.isfinite(intra(m, k)) else np.inf)
            if best == "ddpg_vrt":
                out.append(f"**Supported**: DDPGvRT has the lowest mean intra-driver {what} error "
                           f"({_f(intra('ddpg_vrt', k))}).")
            else:
                out.append(f"**Not supported**: DDPGvRT is not the most accurate on {what} "
                           f"({_f(intra('ddpg_vrt', k))}); {F.label(best)} is ({_f(intra(best, k))}).")
        v = intra("ddpg_vrt")
        out.append(f"The paper reports 18 % spacing and 5 % speed error for DDPGvRT; this run gives "
                   f"{100 * v:.1f} % and {100 * intra('ddpg_vrt', 'speed_rmspe'):.1f} %.")
    with_inter = [m for m in models if "inter_mean" in models[m]]
    if with_inter:
        higher = [m for m in with_inter if models[m]["inter_mean"]["spacing_rmspe"]["mean"] > intra(m)]
        if len(higher) == len(with_inter):
            out.append("**Supported**: inter-driver spacing errors exceed intra-driver errors for every model.")
        else:
            lower = sorted(set(with_inter) - set(higher))
            out.append("**Partly supported**: inter-driver spacing errors exceed intra-driver errors for "
                       f"{len(higher)} of {len(with_inter)} models (not for {', '.join(F.label(m) for m in lower)}).")
    t4 = models.get("ddpg_vrt", {}).get("table4")
    if t4 and all(np.isfinite(t4[a][b]) for a in t4 for b in t4[a]):
        same = t4["aggressive"]["aggressive"] < t4["aggressive"]["conservative"] and \
            t4["conservative"]["conservative"] < t4["conservative"]["aggressive"]
        out.append(("**Supported**" if same else "**Not supported**") +
                   ": models generalise better to drivers of the calibration driver's own style (Table 4).")
    for rt, base in (("ddpg_srt", "ddpg_s"), ("nna_rt", "nna")):
        if rt in models and base in models:
            worse = intra(rt) > intra(base)
            out.append(("**Supported**" if worse else "**Not supported**") +
                       f": {F.label(rt)} is less accurate on spacing than {F.label(base)} "
                       f"({_f(intra(rt))} vs {_f(intra(base))}), the paper's reason for leaving it out of Table 3.")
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
        f"{results['description']}",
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
        "other driver. Mean ± standard deviation over drivers.",
        "",
        headline_md(results),
        "",
    ]
    at_bounds = bounds_md(results)
    if at_bounds:
        lines += [at_bounds, ""]
    if d["name"] != "synthetic":
        lines += ["## Spacing MSE and collisions (the car-following benchmarks' figures)", "", real_data_md(results), ""]
    if "fig7" in figs:
        lines += [f"![Figure 7]({figs['fig7']})", ""]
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
    if "fig8" in figs:
        lines += ["## Figure 8: a stable and a dynamic validation period", "", f"![Figure 8]({figs['fig8']})", ""]
    lines += ["## Figure 9: inter-driver matrices", ""]
    for k in ("fig9_spacing", "fig9_speed"):
        if k in figs:
            lines += [f"![{k}]({figs[k]})", ""]
    lines += ["## Table 4: DDPGvRT inter-driver spacing error by driving style", "",
              table4_md(results["models"].get("ddpg_vrt", {}).get("table4")), ""]
    lines += ["## Adaptivity (section 6.3, Figure 10)", ""]
    if "fig10" in figs:
        lines += [f"![Figure 10]({figs['fig10']})", ""]
    else:
        lines += ["_Not run: needs the DDPGvRT models and at least three drivers._", ""]
    lines += ["## Collisions", "", "| Model | intra-driver | inter-driver |", "|---|---|---|"]
    for m, r in results["models"].items():
        c = r["collisions"]
        inter = f"{c['inter']}/{c['inter_periods']}" if "inter" in c else "–"
        lines.append(f"| {F.label(m)} | {c['validation']}/{c['validation_periods']} | {inter} |")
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
