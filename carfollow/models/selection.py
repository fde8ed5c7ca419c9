"""The one selection protocol: which calibration periods a model kind may choose by.

Every kind that selects among candidates or stops early (DDPG's episode choice, NNa's and
RNN's early stopping, IDM's best of several GA runs) holds out the same slice of each driver's
calibration periods, trains on the rest and chooses on that slice; the validation periods never
influence a choice. Kinds that neither select nor stop early (Loess, zero) fit on all calibration
periods. The slice depends on the driver's periods and on ``fraction`` only (not on any model
seed), so every kind and every seed of a run sees the same slice (docs/deviations.md item 27).
"""

from __future__ import annotations

from collections.abc import Sequence

from ..data.dataset import Period

#: Default share of a driver's calibration periods held out for selection (10 of the paper's 70).
DEFAULT_HOLDOUT = 0.15


def holdout_count(n_periods: int, fraction: float) -> int:
    """Periods held out of ``n_periods``: ``round(fraction * n)``, at least 1 and at most n - 1
    (0 when ``fraction`` is 0 or the driver has a single period)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"selection_holdout must be in [0, 1), got {fraction}")
    if fraction == 0.0 or n_periods < 2:
        return 0
    return min(n_periods - 1, max(1, round(fraction * n_periods)))


def selection_split(calibration: Sequence[Period], fraction: float) -> tuple[list[Period], list[Period]]:
    """(periods to fit on, held-out selection slice) of one driver's calibration periods: the
    slice is the last ``holdout_count`` periods in data order (for recorded data, the latest
    ones), so it is the same for every kind and seed. Validation periods must not be passed in."""
    periods = list(calibration)
    bad = [p for p in periods if p.split != "calibration"]
    if bad:
        raise ValueError(f"selection_split: period {bad[0].period!r} of driver {bad[0].driver!r} is a "
                         f"{bad[0].split} period; the selection slice is drawn from calibration periods only")
    n = holdout_count(len(periods), fraction)
    return (periods[:-n], periods[-n:]) if n else (periods, [])
