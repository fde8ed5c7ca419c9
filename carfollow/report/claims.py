"""The paper's claims (abstract, sections 5-6), one table row each: the paper's figure, this run's
[95 % interval], the test that decides it, its p, and a verdict.

Verdicts: **reproduced** (the test separates the models in the paper's direction at 5 %, Holm-adjusted
where the test is one of a family), **contradicted** (separated, the other way), **not reproduced**
(not separable although the design could separate them), **not testable** (too few units for
any test of the family to reach 5 %: the smallest possible Holm-adjusted p, m x 2 / 2^n for m tests
on n non-zero differences, is above it), **not comparable** (a figure measured on other drivers: the paper's Shanghai drivers
are not these), **not run** (the run lacks a model or stage the claim needs). Every test is read
from ``results.json`` (:mod:`carfollow.analysis.comparison`) except the inter-driver family and
the adaptivity test, which are computed here from its per-driver values with the same functions, so
re-rendering a report never refits anything.
"""

from __future__ import annotations

import math

import numpy as np

from ..analysis import uncertainty as U
from . import figures as F

#: The paper's DDPGvRT errors (abstract) and Table 4's own-style / other-style means.
PAPER_DDPGVRT = {"spacing_rmspe": 0.18, "speed_rmspe": 0.05}
PAPER_TABLE4_OWN = (0.1984 + 0.2259) / 2
PAPER_TABLE4_OTHER = (0.2398 + 0.2705) / 2

_VERDICT = {"better": "reproduced", "worse": "contradicted", "not distinguishable": "not reproduced"}


def _num(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}f}" if abs(x) >= 10 ** -digits or x == 0 else f"{x:.1e}"


def _ci(c: dict | None, digits: int = 3) -> str:
    if not c or c.get("mean") is None or not np.isfinite(c["mean"]):
        return "–"
    low, high = c.get("low"), c.get("high")
    if all(x is None or not np.isfinite(x) for x in (low, high)):  # one value (one pooled driver): no interval
        return _num(c["mean"], digits)
    return f"{_num(c['mean'], digits)} [{_num(low, digits)}, {_num(high, digits)}]"


def unit_key(comp: dict, key: str) -> str:
    """The interval over the units the paired tests run over: on pooled data (unit ``period``) the
    intra-driver spacing error per period, where the driver's own interval (one driver) has none."""
    return "period_spacing_rmspe" if comp.get("unit") == "period" and key == "intra_spacing_rmspe" else key


def _p(row: dict, holm: bool) -> str:
    p = row.get("p_holm") if holm else row.get("p")
    return _num(p, 4) if p is not None else "–"


def _pair(rows: list[dict], a: str, b: str) -> dict | None:
    """The family row of ``a`` vs ``b`` read from ``a``'s side (better: ``a``'s error lower)."""
    for r in rows:
        if {r["a"], r["b"]} == {a, b} and not r.get("reference_row"):
            return U.from_side(r, a)
    return None


def _family_floor(rows: list[dict]) -> tuple[int, int]:
    """(m, n) of a Holm family: its tests and the most non-zero differences any of them has."""
    family = [r for r in rows if not r.get("reference_row")]
    return len(family), max((r.get("nonzero", 0) for r in family), default=0)


class _Table:
    def __init__(self, results: dict):
        comp = results.get("comparison") or {}
        self.results, self.comp = results, comp
        self.models = results.get("models") or {}
        self.ci = comp.get("ci") or {}
        self.unit = comp.get("unit", "driver")
        self.rows: list[tuple[str, ...]] = []

    def ci_of(self, model: str, key: str = "intra_spacing_rmspe") -> str:
        return f"{F.label(model)} {_ci((self.ci.get(model) or {}).get(unit_key(self.comp, key)))}"

    def add(self, claim: str, paper: str, ours: str, test: str, p: str, verdict: str,
            floor: tuple[int, int] | None = None) -> None:
        """``floor`` (family size m, non-zero differences n): a "not reproduced" that no result
        could have turned into a separation is "not testable"."""
        if verdict == "not reproduced" and floor is not None and min(1.0, floor[0] * 2 / 2 ** floor[1]) >= U.ALPHA:
            verdict = "not testable"
        self.rows.append((claim, paper, ours, test, p, verdict))

    def not_run(self, claim: str, paper: str, needs: str) -> None:
        self.add(claim, paper, f"_needs {needs}_", "–", "–", "not run")

    # --- the claims ----------------------------------------------------------------------------
    def lowest(self, model: str, family: str, key: str, what: str) -> None:
        """``model``'s intra-driver error is below every other model's: every one of its pairs in
        the family must say better."""
        claim = f"{F.label(model)} has the lowest intra-driver {what} error of all models (Fig. 7)"
        paper = f"lowest; {100 * PAPER_DDPGVRT[key.replace('intra_', '')]:.0f} % (abstract)"
        rows = self.comp.get(family) or []
        mine = [U.from_side(r, model) for r in rows if model in (r["a"], r["b"]) and not r.get("reference_row")]
        if model not in self.models or not mine:
            pooled_speed = (self.unit == "period" and family == "paired_speed" and model in self.models
                            and len(self.models) > 1)
            return self.not_run(claim, paper, "per-period speed errors, which pooled data does not keep"
                                if pooled_speed else f"{F.label(model)} and another model")
        others = [r["b"] for r in mine]
        best = min(others, key=lambda m: (self.ci.get(m) or {}).get(unit_key(self.comp, key), {}).get("mean", math.inf))
        worse = [F.label(r["b"]) for r in mine if r["verdict"] == "worse"]
        tied = [F.label(r["b"]) for r in mine if r["verdict"] == "not distinguishable"]
        verdict = "contradicted" if worse else "not reproduced" if tied else "reproduced"
        detail = (f"; behind {', '.join(worse)}" if worse else "") + (f"; not separable from {', '.join(tied)}"
                                                                       if tied else "")
        largest = max((r.get("p_holm", math.nan) for r in mine), default=math.nan)
        self.add(claim, paper, f"{self.ci_of(model, key)}; best other: {self.ci_of(best, key)}",
                 f"its {len(mine)} pairs of the all-pairs family{detail}", f"largest {_num(largest, 4)} (Holm)",
                 verdict, _family_floor(rows))

    def pair(self, claim: str, paper: str, a: str, b: str, family: str = "paired",
             key: str = "intra_spacing_rmspe") -> None:
        """``a``'s error is below ``b``'s, by their row of the all-pairs family (Holm)."""
        if a not in self.models or b not in self.models:
            return self.not_run(claim, paper, f"{F.label(a)} and {F.label(b)}")
        row = _pair(self.comp.get(family) or [], a, b)
        if row is None:
            return self.not_run(claim, paper, "the paired comparison")
        self.add(claim, paper, f"{self.ci_of(a, key)} vs {self.ci_of(b, key)}; median difference "
                 f"{_num(row['median_difference'], 4)}", f"Wilcoxon over {row['n']} {self.unit}s, all-pairs family",
                 _p(row, holm=True), _VERDICT[row["verdict"]], _family_floor(self.comp.get(family) or []))

    def variant(self, rt: str, base: str) -> None:
        """The paper's reason to leave a reaction-time variant out of Table 3: it is worse than its base."""
        claim = f"{F.label(rt)} is less accurate than {F.label(base)} (why Table 3 leaves it out)"
        row = (self.comp.get("variants") or {}).get(f"{rt}_vs_{base}")
        if row is None:
            return self.not_run(claim, "worse (section 5.2, no figure)", f"{F.label(rt)} and {F.label(base)}")
        verdict = {"worse": "reproduced", "better": "contradicted", "not distinguishable": "not reproduced"}[row["verdict"]]
        self.add(claim, "worse (section 5.2, no figure)", f"{self.ci_of(rt)} vs {self.ci_of(base)}; median "
                 f"difference {_num(row['median_difference'], 4)}", f"Wilcoxon over {row['n']} {self.unit}s, one test",
                 _p(row, holm=False), verdict, (1, row["nonzero"]))

    def figure(self, model: str = "ddpg_vrt") -> None:
        """The abstract's 18 % / 5 %: measured on the paper's drivers, so only set beside ours."""
        claim = f"{F.label(model)}'s spacing and speed errors are 18 % and 5 % (abstract)"
        paper = "18 % spacing, 5 % speed"
        if model not in self.models:
            return self.not_run(claim, paper, F.label(model))
        data = (self.results.get("data") or {}).get("name", "")
        self.add(claim, paper, f"spacing {_ci((self.ci.get(model) or {}).get('intra_spacing_rmspe'))}, speed "
                 f"{_ci((self.ci.get(model) or {}).get('intra_speed_rmspe'))}",
                 f"none: other drivers ({data or 'this data'}, not the Shanghai study)", "–", "not comparable")

    def generalises(self, model: str = "ddpg_vrt") -> None:
        """The lowest inter-driver error (Fig. 9): every pair of models on the per-calibration-driver
        inter-driver error (each driver's model on every other driver), Holm over all pairs."""
        claim = f"{F.label(model)} generalises best: the lowest inter-driver spacing error (Fig. 9)"
        per_unit = self.comp.get("per_unit") or {}
        values = {m: per_unit[m]["inter_spacing_rmspe"] for m in self.models
                  if (per_unit.get(m) or {}).get("inter_spacing_rmspe")}
        if model not in values or len(values) < 2:
            return self.not_run(claim, "lowest (Fig. 9)", f"{F.label(model)}, another model and several drivers")
        rows = U.all_pairs(values, unit="calibration driver")
        mine = [U.from_side(r, model) for r in rows if model in (r["a"], r["b"])]
        worse = [F.label(r["b"]) for r in mine if r["verdict"] == "worse"]
        tied = [F.label(r["b"]) for r in mine if r["verdict"] == "not distinguishable"]
        verdict = "contradicted" if worse else "not reproduced" if tied else "reproduced"
        best = min((m for m in values if m != model),
                   key=lambda m: (self.ci.get(m) or {}).get("inter_spacing_rmspe", {}).get("mean", math.inf))
        detail = (f"; behind {', '.join(worse)}" if worse else "") + (f"; not separable from {', '.join(tied)}"
                                                                       if tied else "")
        self.add(claim, "lowest (Fig. 9)", f"{self.ci_of(model, 'inter_spacing_rmspe')}; best other: "
                 f"{self.ci_of(best, 'inter_spacing_rmspe')}",
                 f"its {len(mine)} pairs, Wilcoxon over calibration drivers, Holm over all {len(rows)} pairs{detail}",
                 f"largest {_num(max(r['p_holm'] for r in mine), 4)} (Holm)", verdict, _family_floor(rows))

    def inter_above_intra(self) -> None:
        claim = "Inter-driver errors exceed intra-driver errors, for every model (Fig. 7, section 7)"
        iv = self.comp.get("inter_vs_intra") or []
        if not iv:
            return self.not_run(claim, "every model", "several drivers")
        higher = [r for r in iv if r["verdict"] == "better"]  # intra lower than inter
        reversed_ = [F.label(r["model"]) for r in iv if r["verdict"] == "worse"]
        tied = [F.label(r["model"]) for r in iv if r["verdict"] == "not distinguishable"]
        verdict = "contradicted" if reversed_ else "not reproduced" if tied else "reproduced"
        detail = (f"; reversed for {', '.join(reversed_)}" if reversed_ else "") + (
            f"; not separable for {', '.join(tied)}" if tied else "")
        self.add(claim, "every model", f"{len(higher)} of {len(iv)} models{detail}",
                 "Wilcoxon intra vs inter over calibration drivers, Holm over the models",
                 f"largest {_num(max(r['p_holm'] for r in iv), 4)} (Holm)", verdict, _family_floor(iv))

    def table4(self) -> None:
        claim = "Models generalise better to drivers of the calibration driver's own style (Table 4)"
        paper = f"own style {PAPER_TABLE4_OWN:.3f}, other {PAPER_TABLE4_OTHER:.3f}"
        t4 = self.comp.get("table4") or {}
        test = t4.get("test")
        if not test:
            return self.not_run(claim, paper, "DDPGvRT and both styles")
        cells = {(c, v): (t4.get(c) or {}).get(v) or {} for c in ("aggressive", "conservative")
                 for v in ("aggressive", "conservative")}

        def mean(pairs):
            vals = [cells[p].get("mean") for p in pairs if cells[p].get("mean") is not None]
            return float(np.mean(vals)) if vals else math.nan

        own = mean([("aggressive", "aggressive"), ("conservative", "conservative")])
        other = mean([("aggressive", "conservative"), ("conservative", "aggressive")])
        self.add(claim, paper, f"own style {_num(own)}, other {_num(other)} (DDPGvRT; mean of the cells); median own "
                 f"minus other {_num(test['median_difference'], 4)}",
                 f"Wilcoxon own vs other style over {test['n']} calibration drivers, one test", _p(test, holm=False),
                 _VERDICT[test["verdict"]], (1, test["nonzero"]))

    def adaptivity(self) -> None:
        claim = "Retraining on a new driver lowers the error on that driver (Fig. 10)"
        paper = "final below initial in every case"
        adapt = self.results.get("adaptivity") or {}
        runs = [r for r in adapt.get("runs") or [] if r["source"] != r["target"]]
        if not runs:
            return self.not_run(claim, paper, "the adaptivity stage")
        # on the target's validation periods, which the retraining never sees
        first = {f"{r['source']}->{r['target']}": r["validation_spacing_rmspe"][0] for r in runs}
        last = {f"{r['source']}->{r['target']}": r["validation_spacing_rmspe"][-1] for r in runs}
        test = U.paired_test(last, first)
        lowered = sum(last[k] < first[k] for k in first)
        verdict = _VERDICT[U.verdict(test["p"], test["signed_rank_sum"])]
        self.add(claim, paper, f"lowered in {lowered} of {len(runs)} cases; median change "
                 f"{_num(test['median_difference'], 4)} on the target driver's validation periods",
                 f"Wilcoxon final vs initial over the {len(runs)} cross-driver cases, one test (smallest possible p "
                 f"{_num(2 / 2 ** len(runs), 4)})", _num(test["p"], 4), verdict, (1, test["nonzero"]))


def claims(results: dict) -> list[tuple[str, ...]]:
    """Rows (claim, paper, ours, test, p, verdict) for the paper's claims, in the paper's order."""
    t = _Table(results)
    t.lowest("ddpg_vrt", "paired", "intra_spacing_rmspe", "spacing")
    t.lowest("ddpg_vrt", "paired_speed", "intra_speed_rmspe", "speed")
    t.figure("ddpg_vrt")
    t.pair("Speed reward beats spacing reward: DDPGv below DDPGs (section 6.1)", "DDPGv below DDPGs (Fig. 7)",
           "ddpg_v", "ddpg_s")
    t.pair("Speed reward beats spacing reward, with the reaction window: DDPGvRT below DDPGsRT",
           "implied: DDPGvRT lowest, DDPGsRT left out as worse", "ddpg_vrt", "ddpg_srt")
    t.pair("The 1 s reaction window helps: DDPGvRT below DDPGv", "DDPGvRT below DDPGv (Fig. 7)", "ddpg_vrt", "ddpg_v")
    t.pair("DDPGvRT is below the traditional model, IDM", "below (Fig. 7; its numbers are not in the text)",
           "ddpg_vrt", "idm")
    for other in ("nna", "rnn", "loess"):
        t.pair(f"DDPGvRT is below the data-driven {F.label(other)}", "below (Fig. 7)", "ddpg_vrt", other)
    t.generalises("ddpg_vrt")
    t.inter_above_intra()
    t.table4()
    t.adaptivity()
    t.variant("ddpg_srt", "ddpg_s")
    t.variant("nna_rt", "nna")
    return t.rows


def claims_md(results: dict) -> str:
    rows = claims(results)
    counts = {v: sum(r[-1] == v for r in rows) for v in
              ("reproduced", "not reproduced", "contradicted", "not testable", "not comparable", "not run")}
    lines = ["Each claim of the paper with the paper's figure, this run's (mean [95 % BCa interval] over "
             f"{(results.get('comparison') or {}).get('unit', 'driver')}s, validation spacing RMSPE unless it says "
             "otherwise), the test that decides it and its p. Verdicts at 5 %: reproduced (separated in the "
             "paper's direction), contradicted (separated the other way), not reproduced (not separable), not "
             "testable (too few units for the test to reach 5 % whatever the errors), not comparable (a figure of the "
             "paper's own drivers). " + "; ".join(f"{v}: {n}" for v, n in counts.items() if n)
             + ".", "", "| Claim | Paper | This run | Test | p | Verdict |", "|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(r[:-1]) + f" | **{r[-1]}** |" for r in rows]
    return "\n".join(lines)


#: The models a learner beyond the paper is judged against (issue 27): calibrated IDM, the paper's
#: DDPGvRT and the RNN, the strongest models on the real data measured so far.
YARDSTICKS = ("idm", "ddpg_vrt", "rnn")


def beyond_paper(results: dict) -> list[dict]:
    """Each model the paper's run does not fit (``models`` not in any kind's defaults) against each
    yardstick that ran: the pair's row of the all-pairs family (Holm over every pair), read from
    the model's side, with both intervals and the model's collisions."""
    from ..analysis import seeds as S
    from ..config import default_models

    comp = results.get("comparison") or {}
    models, ci = results.get("models") or {}, comp.get("ci") or {}
    paper = set(default_models())
    rows = []
    for m in models:
        if m in paper:
            continue
        intra = S.intra_collisions(models[m])
        for y in YARDSTICKS:
            row = _pair(comp.get("paired") or [], m, y) if y in models else None
            if row is None:
                continue
            key = unit_key(comp, "intra_spacing_rmspe")
            rows.append({"model": m, "against": y, "row": row, "collisions": intra,
                         "ours": (ci.get(m) or {}).get(key), "theirs": (ci.get(y) or {}).get(key)})
    return rows


def beyond_paper_md(results: dict) -> str | None:
    """The table of :func:`beyond_paper` and the answer to "does a learned model beat calibrated
    IDM separably?" over every learned model of the run; None when no such model ran."""
    rows = beyond_paper(results)
    if not rows:
        return None
    comp = results.get("comparison") or {}
    unit = comp.get("unit", "driver")
    m, n = _family_floor(comp.get("paired") or [])
    testable = min(1.0, m * 2 / 2 ** n) < U.ALPHA if n else False
    lines = [f"Learners not in the paper against calibrated IDM, DDPGvRT and the RNN: intra-driver validation spacing "
             f"RMSPE, mean [95 % interval] over {unit}s; the pair's row of the all-pairs family (Wilcoxon over {unit}s, "
             "Holm over every pair of models). Verdict for the learner: better = its error lower.", "",
             "| Learner | against | learner | other | median difference | Holm p | verdict | learner's collisions |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        row, (c, total) = r["row"], r["collisions"]
        verdict = row["verdict"] if testable or row["verdict"] != "not distinguishable" else "not testable at this size"
        lines.append(f"| {F.label(r['model'])} | {F.label(r['against'])} | {_ci(r['ours'])} | {_ci(r['theirs'])} | "
                     f"{_num(row['median_difference'], 4)} | {_p(row, holm=True)} | {verdict} | {c}/{total} |")
    against_idm = [r for r in rows if r["against"] == "idm"]
    if against_idm:
        # every learned model of the run, the paper's too: does any beat calibrated IDM separably?
        learned = [x for x in (results.get("models") or {}) if x != "idm" and _pair(comp.get("paired") or [], x, "idm")]
        beat = [x for x in learned if _pair(comp["paired"], x, "idm")["verdict"] == "better"]
        if beat:
            answer = f"**Yes**: {', '.join(F.label(x) for x in beat)} beat{'s' if len(beat) == 1 else ''} calibrated IDM separably."
        elif testable:
            answer = (f"**No**: none of the {len(learned)} learned models ({', '.join(F.label(x) for x in learned)}) "
                      "beats calibrated IDM separably on this data.")
        else:
            answer = "**Not testable at this size**: no pair of this family can be separated at 5 %."
        lines += ["", f"Does any learned model beat calibrated IDM separably? {answer}"]
    return "\n".join(lines)
