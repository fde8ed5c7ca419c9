"""Checks every adapter runs before a period enters the package.

Errors name the file, the column and the row, so that a user can find the bad sample in their
own data. Checks that can have innocent causes (kinematic inconsistency from sensor noise) warn
instead of failing.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..errors import UserError
from .dataset import DT, Period

log = logging.getLogger(__name__)

SPEED_RANGE = (0.0, 70.0)  # m/s; 252 km/h is beyond any follower in car-following data


class DataError(UserError, ValueError):
    """A dataset that cannot be used as it is. The message names file, column and row."""


class DataWarning(UserWarning):
    """Something about a dataset that may be fine but deserves a look."""


@dataclass(frozen=True)
class ValidationOptions:
    """What the checks accept; every adapter takes one."""

    dt: float = DT
    """The sampling step every period must have, s."""
    resample: bool = False
    """Linearly resample periods whose time steps are not ``dt`` (never done silently)."""
    check_units: bool = True
    """Reject data whose magnitudes look like feet or ft/s read as metres."""
    consistency_tol: float = 1.0
    """Warn when spacing departs from the integral of relative speed by more than this RMS, m."""
    min_length: int = 2
    """Shortest period accepted, samples."""
    max_spacing: float = 1000.0
    """Largest net gap accepted, m: car following ends long before 1 km (a gap beyond it is a
    sensor or unit error, and would wreck every model's fit)."""
    max_acceleration: float = 20.0
    """Largest |a_follower| accepted where the data gives it, m/s^2 (2 g: no car brakes harder)."""
    platoon_speed_tol: float = 0.1
    """In a platoon, the leader speed of position k must equal the follower speed of position k - 1
    within this (m/s, largest difference): they are the same car."""


def where(source: str, column: str | None = None, row: int | None = None) -> str:
    parts = [source or "<memory>"]
    if column is not None:
        parts.append(f"column {column!r}")
    if row is not None:
        parts.append(f"row {row}")
    return ", ".join(parts)


def require_columns(frame: pd.DataFrame, required, source: str) -> None:
    missing = [c for c in required if c not in frame.columns]
    if missing:
        raise DataError(f"{source}: missing column(s) {missing}; found {list(frame.columns)}")
    if len(frame) == 0:
        raise DataError(f"{source}: the file holds no rows")


def row_of(rows, i: int) -> int:
    """The file row of sample ``i``: ``rows`` is the first sample's row (samples on consecutive
    rows) or an array of every sample's row (the rows were reordered, e.g. sorted by time)."""
    return int(rows[i]) if isinstance(rows, np.ndarray) else int(rows) + i


def check_keys(frame: pd.DataFrame, columns, source: str, row_offset: int = 0) -> None:
    """Key columns (driver, period, split) must be filled on every row: a blank one would drop
    the row from its group without a word."""
    for c in columns:
        col = frame[c]
        blank = col.isna().to_numpy() | (col.astype(str).str.strip() == "").to_numpy()
        if blank.any():
            i = int(np.flatnonzero(blank)[0])
            raise DataError(f"{where(source, c, row_offset + i)}: blank {c} ({int(blank.sum())} such row(s)); "
                            f"every row needs its {c}")


def check_finite(frame: pd.DataFrame, columns, source: str, row_offset: int = 0) -> None:
    for c in columns:
        values = pd.to_numeric(frame[c], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            first = frame[c].iloc[i]
            shown = str(first.item()) if isinstance(first, np.generic) else repr(first)  # inf, not np.float64(inf)
            raise DataError(f"{where(source, c, row_offset + i)}: {int(bad.sum())} non-numeric, NaN or infinite "
                            f"value(s) (first: {shown})")


def regular_time(t: np.ndarray, opts: ValidationOptions, source: str, row_offset=0) -> bool:
    """True when ``t`` is on a uniform ``opts.dt`` grid; raises (or returns False to resample) otherwise.
    ``row_offset``: see :func:`row_of`."""
    if len(t) < 2:
        return True
    steps = np.diff(t)
    bad = np.abs(steps - opts.dt) > 1e-3 * opts.dt + 1e-6
    if not bad.any():
        return True
    i = int(np.flatnonzero(bad)[0])
    if (steps <= 0).any():  # no resampling can fix these: say so, whatever resample is
        j = int(np.flatnonzero(steps <= 0)[0])
        fix = ("resample=true is set, but resampling needs increasing times" if opts.resample
               else "resample=true would not help")
        raise DataError(
            f"{where(source, 't', row_of(row_offset, j + 1))}: time {t[j + 1]:.10g} s does not come after the "
            f"previous sample's {t[j]:.10g} s ({int((steps <= 0).sum())} such sample(s)); {fix}: remove the "
            "duplicate rows, or give each period its own id.")
    if opts.resample:
        log.info("%s: resampling to dt=%.3g s (steps %.3g..%.3g s)", source, opts.dt, steps.min(), steps.max())
        return False
    raise DataError(
        f"{where(source, 't', row_of(row_offset, i + 1))}: time step {steps[i]:.4g} s where {opts.dt:g} s is "
        f"expected ({int(bad.sum())} such steps). Pass resample=true (data.resample=true) to resample "
        "linearly, or fix the data."
    )


def resample_uniform(t: np.ndarray, columns: dict[str, np.ndarray], dt: float) -> tuple[np.ndarray, dict]:
    grid = np.arange(t[0], t[-1] + 1e-9, dt)
    return grid, {k: np.interp(grid, t, v) for k, v in columns.items()}


def check_period(p: Period, opts: ValidationOptions, row_offset=0) -> None:
    """Range checks on one period; ``row_offset`` maps sample index to the source row (:func:`row_of`)."""
    src = p.source
    if len(p) < opts.min_length:
        raise DataError(f"{src}: period {p.period!r} of driver {p.driver!r} has {len(p)} sample(s); "
                        f"at least {opts.min_length} are needed")
    for name, values in (("v_leader", p.v_leader), ("v_follower", p.v_follower), ("spacing", p.spacing)):
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(f"{where(src, name, row_of(row_offset, i))}: NaN or infinite value in period {p.period!r}")
    for name, values in (("v_leader", p.v_leader), ("v_follower", p.v_follower)):
        lo, hi = SPEED_RANGE
        bad = (values < lo - 1e-6) | (values > hi)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{where(src, name, row_of(row_offset, i))}: speed {values[i]:.3g} m/s outside [{lo:g}, {hi:g}] "
                f"in period {p.period!r} (wrong units, or a sign convention?)"
            )
    bad = p.spacing > opts.max_spacing
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{where(src, 'spacing', row_of(row_offset, i))}: spacing {p.spacing[i]:.3g} m > {opts.max_spacing:g} m "
            f"in period {p.period!r}: no car-following gap is that long (a sensor or unit error?)")
    if p.a_follower is not None:
        bad = ~np.isfinite(p.a_follower) | (np.abs(p.a_follower) > opts.max_acceleration)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{where(src, 'a_follower', row_of(row_offset, i))}: acceleration {p.a_follower[i]:.3g} m/s^2 "
                f"beyond +-{opts.max_acceleration:g} m/s^2 in period {p.period!r} (wrong units?)")
    bad = p.spacing <= 0
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{where(src, 'spacing', row_of(row_offset, i))}: spacing {p.spacing[i]:.3g} m <= 0 in period "
            f"{p.period!r}; spacing must be the positive net gap (bumper to bumper)"
        )


def kinematic_mismatch(p: Period, dt: float = DT) -> float:
    """RMS gap between recorded spacing and spacing integrated from relative speed (trapezoid), m."""
    dv = p.rel_speed
    integrated = p.spacing[0] + np.concatenate([[0.0], np.cumsum((dv[1:] + dv[:-1]) * 0.5 * dt)])
    return float(np.sqrt(np.mean((integrated - p.spacing) ** 2)))


def check_consistency(periods: list[Period], opts: ValidationOptions, dt: float = DT) -> None:
    if not periods or opts.consistency_tol <= 0:
        return
    errs = np.array([kinematic_mismatch(p, dt) for p in periods])
    bad = np.flatnonzero(errs > opts.consistency_tol)
    if len(bad):
        worst = int(bad[np.argmax(errs[bad])])
        warnings.warn(
            f"{len(bad)} of {len(periods)} period(s) have spacing that departs from the integral of "
            f"relative speed by more than {opts.consistency_tol:g} m RMS (worst {errs[worst]:.2f} m: "
            f"{periods[worst].source}, period {periods[worst].period!r}). Speeds and spacing may come "
            "from different sensors or be misaligned.",
            DataWarning, stacklevel=3,
        )


def check_units(periods: list[Period], opts: ValidationOptions, source: str, dt: float = DT) -> None:
    """Catch feet (ft, ft/s) read as metres: magnitudes 3.28x too large for human driving.

    Scale-free checks (time gap, kinematic consistency) cannot see a unit mix-up, so this looks
    at quantities with a physical scale: accelerations beyond what drivers use, standstill gaps
    of a bus length, and follower speeds beyond motorway speeds. Two of the three must fire.
    """
    if not opts.check_units or not periods:
        return
    v = np.concatenate([p.v_follower for p in periods])
    s = np.concatenate([p.spacing for p in periods])
    a = np.concatenate([np.diff(p.v_follower) / dt for p in periods if len(p) > 1])
    reasons = []
    a99 = float(np.percentile(np.abs(a), 99)) if len(a) else 0.0
    if a99 > 4.5:
        reasons.append(f"99th percentile of |acceleration| is {a99:.1f} m/s^2 (drivers rarely exceed 3)")
    slow = s[v < 1.0]
    if len(slow) >= 50 and np.median(slow) > 7.0:
        reasons.append(f"median gap below 1 m/s is {np.median(slow):.1f} m (standstill gaps are 2-5 m)")
    v999 = float(np.percentile(v, 99.9))
    if v999 > 45.0:
        reasons.append(f"99.9th percentile of follower speed is {v999:.1f} m/s ({v999 * 3.6:.0f} km/h)")
    # One signal alone has innocent causes (noisy accelerations, creeping queues, a fast motorway);
    # feet read as metres trip at least two.
    if len(reasons) >= 2:
        raise DataError(
            f"{source}: magnitudes are implausible for metres and m/s: " + "; ".join(reasons)
            + ". Feet read as metres give exactly this (1 ft = 0.3048 m): convert to SI, or pick the "
            "adapter that knows the units (e.g. --format ngsim_i80). Disable with check_units=false."
        )


def check_platoons(periods: list[Period], opts: ValidationOptions, source: str) -> None:
    """The periods of each platoon are one chain of consecutive vehicles: positions 1..K once each,
    the same time samples, and the leader of position k is the follower of position k - 1."""
    groups: dict[str, list[Period]] = {}
    for p in periods:
        if p.platoon:
            groups.setdefault(p.platoon, []).append(p)
    for pid, group in groups.items():
        group = sorted(group, key=lambda p: p.platoon_position)
        positions = [p.platoon_position for p in group]
        if positions != list(range(1, len(group) + 1)):
            raise DataError(f"{source}, column 'platoon_position': platoon {pid!r} has positions {positions}; "
                            f"expected 1..{len(group)}, each once")
        for ahead, p in zip(group, group[1:]):
            if len(p) != len(ahead) or abs(p.t0 - ahead.t0) > 1e-6:
                raise DataError(f"{source}: platoon {pid!r}: position {p.platoon_position} (period {p.period!r}) "
                                f"covers t0={p.t0:g} s, {len(p)} samples, but position {ahead.platoon_position} "
                                f"(period {ahead.period!r}) t0={ahead.t0:g} s, {len(ahead)} samples; a platoon's "
                                "periods must share their time samples")
            diff = np.abs(p.v_leader - ahead.v_follower)
            if diff.max() > opts.platoon_speed_tol:
                i = int(np.argmax(diff))
                raise DataError(f"{source}: platoon {pid!r}: v_leader of position {p.platoon_position} (period "
                                f"{p.period!r}) differs from v_follower of position {ahead.platoon_position} by "
                                f"{diff[i]:.3g} m/s at sample {i} (tolerance {opts.platoon_speed_tol:g}); "
                                "the leader of position k must be the follower of position k - 1")
