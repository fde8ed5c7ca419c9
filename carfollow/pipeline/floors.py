"""Reference rows for every table: what the generator's own law scores, and what doing nothing scores.

* ``zero_acceleration``: zero acceleration (:mod:`carfollow.models.zero`), on any data (left out
  when the run fits the ``zero`` model itself: the same policy would show twice);
* on synthetic data only, each driver's own generating law with its true parameters
  (:class:`data_synth.policy.DriverLawPolicy`), rolled out by the one simulator on the leader
  replayed from data, four ways:

  - ``oracle_noise_free``: the law with its noise off, the expected-best predictor available
    (the noise the data were drawn with is unpredictable, so a prediction can only aim at the
    law's noise-free response);
  - ``oracle``: the noisy law as it generated the data, the mean over ``draws`` seeded noise
    draws (seeds ``seed .. seed + draws - 1``), each draw kept under ``per_draw``;
  - ``memoryless_oracle_noise_free`` and ``memoryless_oracle``: the same without the reaction
    delay (a law of the current state).

None of them is a proven lower bound on a model's error (a model can be closer to one noisy
draw than the law is), so the report calls them references. Each row says what it is
(``label``, ``what``) and has the same shape as a model's entry in results.json: ``intra`` (per
driver, the validation metrics), ``inter`` (a driver's law on every period of every driver, both
splits, as :func:`carfollow.pipeline.validation.inter_driver`; for ``zero_acceleration`` every
row is the same) and, with one pooled driver, ``per_period`` (each validation period's spacing
RMSPE, the paired unit). A noisy row's ``intra``, ``inter`` and ``per_period`` are the means over
its draws (counts summed), ``intra_mean`` carries each draw's mean over drivers (``draws``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from ..data.dataset import Dataset, PeriodBatch
from ..models.zero import ZeroPolicy
from ..sim.metrics import evaluate, evaluate_groups, summarize
from ..sim.simulator import simulate

log = logging.getLogger(__name__)

#: Noise draws of a noisy reference row (its mean and spread).
DRAWS = 5

LABELS = {"zero_acceleration": "Zero acc.",
          "oracle_noise_free": "Generator's law, noise off",
          "oracle": "Generator's law, noisy",
          "memoryless_oracle_noise_free": "Memoryless law, noise off",
          "memoryless_oracle": "Memoryless law, noisy"}
WHAT = {"zero_acceleration": "zero acceleration: the follower keeps its initial speed; what doing nothing scores",
        "oracle_noise_free": "each driver's generating law with its true parameters and its noise off: the "
                             "expected-best predictor available (a reference, not a proven lower bound)",
        "oracle": "each driver's generating law with its true parameters and noise, as it generated the data: "
                  "the mean over {draws} seeded noise draws (spread: the draws' lowest and highest mean)",
        "memoryless_oracle_noise_free": "the generating law without its reaction delay (a law of the current "
                                        "state), noise off",
        "memoryless_oracle": "the generating law without its reaction delay, noisy: the mean over {draws} "
                             "seeded noise draws"}
COUNTS = ("collisions", "periods", "samples")


def _rows(policy_for, drivers: list[str], ds: Dataset, n_models: int) -> dict:
    """``intra`` and ``inter`` of a policy with one model row per driver (or one shared row)."""
    val = [ds.select(d, split="validation").periods for d in drivers]
    out: dict = {}
    if all(val):
        batch = PeriodBatch.stack(val)
        scores = summarize(evaluate(simulate(policy_for(len(drivers)), batch, n_models=len(drivers))))
        out["intra"] = dict(zip(drivers, scores))
    if len(drivers) > 1:
        periods = [p for p in ds.periods if p.driver in drivers]
        index = {d: k for k, d in enumerate(drivers)}
        groups = torch.as_tensor([index[p.driver] for p in periods], dtype=torch.long)
        roll = simulate(policy_for(n_models), PeriodBatch.from_periods(periods), n_models=n_models)
        g = evaluate_groups(roll, groups, len(drivers))
        mats = {k: g[k].double().numpy() for k in ("spacing_rmspe", "speed_rmspe", "collisions", "periods")}
        if n_models == 1:
            mats = {k: np.repeat(v, len(drivers), axis=0) for k, v in mats.items()}
        out["inter"] = {"drivers": drivers, **{k: v.tolist() for k, v in mats.items()}}
    if len(drivers) == 1 and val[0]:
        per = evaluate(simulate(policy_for(1), PeriodBatch.from_periods(val[0])), per_period=True)
        out["per_period"] = dict(zip([p.period for p in val[0]], per["spacing_rmspe"][0].double().tolist()))
    return out


def _mean_over_draws(draws: list[dict]) -> dict:
    """One row from several draws' rows: rates averaged, counts summed."""
    out: dict = {}
    if all("intra" in d for d in draws):
        out["intra"] = {drv: {k: (int(sum(d["intra"][drv][k] for d in draws)) if k in COUNTS
                                  else float(np.mean([d["intra"][drv][k] for d in draws])))
                              for k in draws[0]["intra"][drv]}
                        for drv in draws[0]["intra"]}
    if all("inter" in d for d in draws):
        inter = {"drivers": draws[0]["inter"]["drivers"]}
        for k in ("spacing_rmspe", "speed_rmspe", "collisions", "periods"):
            stack = np.array([d["inter"][k] for d in draws], dtype=float)
            inter[k] = (stack.sum(0) if k in COUNTS else stack.mean(0)).tolist()
        out["inter"] = inter
    if all("per_period" in d for d in draws):
        out["per_period"] = {p: float(np.mean([d["per_period"][p] for d in draws])) for p in draws[0]["per_period"]}
    return out


def _intra_mean(row: dict) -> dict:
    """Mean over drivers per metric; with draws, each draw's mean and their lowest and highest."""
    out = {}
    for metric in ("spacing_rmspe", "speed_rmspe"):
        vals = [s[metric] for s in row.get("intra", {}).values()]
        out[metric] = {"mean": float(np.nanmean(vals)) if vals else float("nan")}
        if row.get("per_draw"):
            per = [float(np.nanmean([s[metric] for s in d.get("intra", {}).values()]))
                   for d in row["per_draw"].values()]
            out[metric].update(draws=per, low=min(per), high=max(per))
    return out


def floors_stage(ds: Dataset, seed: int = 0, draws: int = DRAWS, zero: bool = True) -> dict[str, dict]:
    """The reference rows present for these data (the generator's law needs its drivers.csv);
    ``zero=False`` leaves out the zero-acceleration row (the run fits the zero model itself)."""
    if draws < 1:
        raise ValueError(f"draws={draws}: a noisy reference row needs at least one noise draw")
    drivers = ds.drivers
    out = {}
    if zero:
        out["zero_acceleration"] = {"label": LABELS["zero_acceleration"], "what": WHAT["zero_acceleration"],
                                    **_rows(lambda m: ZeroPolicy(), drivers, ds, 1)}
    params = None
    if ds.source:
        from data_synth.policy import read_drivers

        params = read_drivers(Path(ds.source))
    if params and all(d in params for d in drivers):
        from data_synth.policy import DriverLawPolicy

        laws = [params[d] for d in drivers]
        for name, delay in (("oracle", True), ("memoryless_oracle", False)):
            log.info("reference %s: %d drivers' own laws on their periods, noise off and %d noise draws",
                     name, len(drivers), draws)
            quiet = f"{name}_noise_free"
            out[quiet] = {"label": LABELS[quiet], "what": WHAT[quiet], "noise": False,
                          **_rows(lambda m, delay=delay: DriverLawPolicy(laws, seed, reaction_delay=delay, noise=False),
                                  drivers, ds, len(drivers))}
            seeds = list(range(seed, seed + draws))
            per_draw = {str(s): _rows(lambda m, s=s, delay=delay: DriverLawPolicy(laws, s, reaction_delay=delay),
                                      drivers, ds, len(drivers)) for s in seeds}
            out[name] = {"label": f"{LABELS[name]} ({draws} draws)" if draws > 1 else LABELS[name],
                         "what": WHAT[name].format(draws=draws), "noise": True, "seeds": seeds,
                         **_mean_over_draws(list(per_draw.values())), "per_draw": per_draw}
    elif params is not None:
        log.warning("drivers.csv beside %s does not list every driver: no rows of the generator's law", ds.source)
    for row in out.values():
        row["intra_mean"] = _intra_mean(row)
    return out
