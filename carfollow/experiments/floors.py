"""Reference rows for every table: what the data let any model reach, and what doing nothing scores.

* ``zero_acceleration``: zero acceleration (:mod:`carfollow.models.zero`), on any data;
* ``oracle`` (synthetic data only): each driver's own generating law, true parameters and noise
  (:class:`data_synth.policy.DriverLawPolicy`), rolled out by the one simulator on the leader
  replayed from data;
* ``memoryless_oracle`` (synthetic only): the same law with its reaction delay removed.

Each row has the same shape as a model's entry in results.json: ``intra`` (per driver, the
validation metrics), ``inter`` (a driver's law on every period of every driver, both splits, as
:func:`carfollow.experiments.validation.inter_driver`; for ``zero_acceleration`` every row is the same) and,
with one pooled driver, ``per_period`` (each validation period's spacing RMSPE, the paired unit).
The oracle's noise is one seeded draw (``seed``); its score is itself random.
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

LABELS = {"oracle": "Oracle (true law)", "memoryless_oracle": "Memoryless oracle", "zero_acceleration": "Zero acc."}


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


def floors_stage(ds: Dataset, seed: int = 0) -> dict[str, dict]:
    """The reference rows present for these data (``oracle`` rows need the generator's drivers.csv)."""
    drivers = ds.drivers
    out = {"zero_acceleration": {"label": LABELS["zero_acceleration"], **_rows(lambda m: ZeroPolicy(), drivers, ds, 1)}}
    params = None
    if ds.source:
        from data_synth.policy import read_drivers

        params = read_drivers(Path(ds.source))
    if params and all(d in params for d in drivers):
        from data_synth.policy import DriverLawPolicy

        laws = [params[d] for d in drivers]
        for name, delay in (("oracle", True), ("memoryless_oracle", False)):
            log.info("floor %s: %d drivers' own laws on their periods", name, len(drivers))
            out[name] = {"label": LABELS[name], "seed": seed,
                         **_rows(lambda m, delay=delay: DriverLawPolicy(laws, seed, reaction_delay=delay),
                                 drivers, ds, len(drivers))}
    elif params is not None:
        log.warning("drivers.csv beside %s does not list every driver: no oracle rows", ds.source)
    for row in out.values():
        for metric in ("spacing_rmspe", "speed_rmspe"):
            vals = [s[metric] for s in row.get("intra", {}).values()]
            row.setdefault("intra_mean", {})[metric] = {"mean": float(np.nanmean(vals)) if vals else float("nan")}
    return out
