"""The one in-memory representation of a car-following dataset.

A dataset is a list of *periods* (car-following events). Each period belongs to one driver,
carries a split label (``calibration`` or ``validation``) and holds 10 Hz samples of the
leader's speed, the follower's speed and the net spacing, in SI units, plus the follower's
acceleration when the source records it. Everything downstream (simulator, models, reports)
reads this class; adapters in :mod:`carfollow.data.adapters` build it from files.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

DT = 0.1  # s; the paper's sampling and simulation step
SPLITS = ("calibration", "validation")

#: Columns of the package's own long-table format (see docs/data.md).
NATIVE_COLUMNS = ("driver", "period", "split", "t", "v_leader", "v_follower", "spacing", "a_follower")
#: Optional columns of the long table for consecutive-vehicle chains (docs/data.md, "Platoons").
PLATOON_COLUMNS = ("platoon", "platoon_position")
REQUIRED_NATIVE_COLUMNS = ("driver", "period", "t", "v_leader", "v_follower", "spacing")


@dataclass
class Period:
    """One car-following event, SI units, uniform ``dt`` steps."""

    driver: str
    period: str
    split: str
    v_leader: np.ndarray  # m/s, shape (T,)
    v_follower: np.ndarray  # m/s, shape (T,)
    spacing: np.ndarray  # net gap, m, shape (T,)
    a_follower: np.ndarray | None = None  # m/s^2, shape (T,), when recorded
    t0: float = 0.0  # s, time of the first sample in the source
    source: str = ""  # file the period came from, for error messages
    platoon: str = ""  # id of the platoon the follower drove in ("" when not part of one)
    platoon_position: int = 0  # 1 = right behind the platoon's first car, k follows k - 1

    def __len__(self) -> int:
        return len(self.v_follower)

    @property
    def rel_speed(self) -> np.ndarray:
        """Relative speed, leader minus follower (the paper's sign: positive = opening)."""
        return self.v_leader - self.v_follower

    def acceleration(self, dt: float = DT) -> np.ndarray:
        """Recorded acceleration, or the one implied by the speed trace under Eq. 3.

        Eq. 3 integrates ``v(t+1) = v(t) + a(t) dt``, so the acceleration that reproduces the
        observed speed exactly is the forward difference; the last sample repeats the previous one.
        """
        if self.a_follower is not None:
            return self.a_follower
        return forward_difference(self.v_follower, dt)


def forward_difference(v: np.ndarray, dt: float = DT) -> np.ndarray:
    if len(v) < 2:
        return np.zeros_like(v)
    a = np.empty_like(v)
    a[:-1] = np.diff(v) / dt
    a[-1] = a[-2]
    return a


@dataclass
class PeriodBatch:
    """Periods padded to a common length, as tensors, for the batched simulator.

    Tensors have shape ``(P, T)`` (periods shared by every model) or ``(M, P, T)`` (one row of
    periods per model, e.g. each driver's own validation set). ``mask`` is True on real samples.
    """

    v_leader: torch.Tensor
    v_follower: torch.Tensor
    spacing: torch.Tensor
    acceleration: torch.Tensor
    mask: torch.Tensor
    lengths: torch.Tensor

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.v_leader.shape)

    def to(self, device=None, dtype=None) -> PeriodBatch:
        def cast(x: torch.Tensor) -> torch.Tensor:
            if x.dtype.is_floating_point:
                return x.to(device=device, dtype=dtype or x.dtype)
            return x.to(device=device)

        return PeriodBatch(*(cast(getattr(self, f)) for f in self._fields()))

    @staticmethod
    def _fields() -> tuple[str, ...]:
        return ("v_leader", "v_follower", "spacing", "acceleration", "mask", "lengths")

    @classmethod
    def from_periods(cls, periods: Sequence[Period], dtype=torch.float32, length: int | None = None) -> PeriodBatch:
        if len(periods) == 0:
            raise ValueError("cannot batch an empty list of periods")
        T = max(len(p) for p in periods) if length is None else length
        P = len(periods)
        arrs = {k: np.zeros((P, T), dtype=np.float64) for k in ("v_leader", "v_follower", "spacing", "acceleration")}
        mask = np.zeros((P, T), dtype=bool)
        for i, p in enumerate(periods):
            n = len(p)
            arrs["v_leader"][i, :n] = p.v_leader
            arrs["v_follower"][i, :n] = p.v_follower
            arrs["spacing"][i, :n] = p.spacing
            arrs["acceleration"][i, :n] = p.acceleration()
            mask[i, :n] = True
            # Pad with the last leader speed so that padded steps stay finite and harmless.
            arrs["v_leader"][i, n:] = p.v_leader[-1]
            arrs["v_follower"][i, n:] = p.v_follower[-1]
            arrs["spacing"][i, n:] = p.spacing[-1]
        t = {k: torch.as_tensor(v, dtype=dtype) for k, v in arrs.items()}
        return cls(
            t["v_leader"], t["v_follower"], t["spacing"], t["acceleration"],
            torch.as_tensor(mask), torch.as_tensor([len(p) for p in periods], dtype=torch.long),
        )

    @classmethod
    def stack(cls, groups: Sequence[Sequence[Period]], dtype=torch.float32) -> PeriodBatch:
        """One row of periods per model: shape ``(M, P_max, T_max)``.

        Rows with fewer periods are padded with a stationary dummy period (10 m/s, 10 m apart)
        that is fully masked, so it is simulated harmlessly and never counted.
        """
        P = max(len(g) for g in groups)
        T = max(len(p) for g in groups for p in g)
        dummy = Period("", "<pad>", "", np.full(1, 10.0), np.full(1, 10.0), np.full(1, 10.0))
        rows = []
        for g in groups:
            n_pad = P - len(g)
            b = cls.from_periods(list(g) + [dummy] * n_pad, dtype=dtype, length=T)
            if n_pad:
                b.mask[len(g):] = False
                b.lengths[len(g):] = 0
            rows.append(b)
        return cls(*(torch.stack([getattr(r, f) for r in rows]) for f in cls._fields()))


@dataclass
class Dataset:
    """A car-following dataset: periods plus where they came from."""

    periods: list[Period]
    name: str = ""
    source: str = ""
    dt: float = DT
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.periods)

    def __iter__(self):
        return iter(self.periods)

    @property
    def drivers(self) -> list[str]:
        seen: dict[str, None] = {}
        for p in self.periods:
            seen.setdefault(p.driver, None)
        return list(seen)

    @property
    def n_samples(self) -> int:
        return sum(len(p) for p in self.periods)

    @property
    def minutes(self) -> float:
        return self.n_samples * self.dt / 60.0

    def select(self, drivers: Iterable[str] | str | None = None, split: str | None = None) -> Dataset:
        """The periods of some drivers and/or one split (``calibration``/``validation``)."""
        if split is not None and split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
        if isinstance(drivers, str):
            drivers = [drivers]
        keep = None if drivers is None else set(drivers)
        if keep is not None:
            unknown = keep - set(self.drivers)
            if unknown:
                raise KeyError(f"{self.source or self.name}: no driver(s) {sorted(unknown)}; have {self.drivers[:10]}...")
        periods = [p for p in self.periods if (keep is None or p.driver in keep) and (split is None or p.split == split)]
        return replace(self, periods=periods)

    def pooled(self, driver: str = "pooled") -> Dataset:
        """All periods relabelled as one driver (for data without repeated drivers, e.g. NGSIM)."""
        return replace(self, periods=[replace(p, driver=driver) for p in self.periods])

    def batch(self, dtype=torch.float32) -> PeriodBatch:
        return PeriodBatch.from_periods(self.periods, dtype=dtype)

    # --- the package's own long-table format -------------------------------------------------
    def to_frame(self) -> pd.DataFrame:
        frames = []
        for p in self.periods:
            n = len(p)
            frames.append(pd.DataFrame({
                "driver": p.driver, "period": p.period, "split": p.split,
                "t": p.t0 + self.dt * np.arange(n),
                "v_leader": p.v_leader, "v_follower": p.v_follower, "spacing": p.spacing,
                "a_follower": p.a_follower if p.a_follower is not None else np.full(n, np.nan),
            }))
        if not frames:
            return pd.DataFrame(columns=list(NATIVE_COLUMNS))
        frame = pd.concat(frames, ignore_index=True)
        if any(p.platoon for p in self.periods):
            frame["platoon"] = np.repeat([p.platoon for p in self.periods], [len(p) for p in self.periods])
            frame["platoon_position"] = np.repeat([p.platoon_position for p in self.periods],
                                                  [len(p) for p in self.periods])
        return frame

    def platoons(self) -> dict[str, list[Period]]:
        """Platoon id -> its periods ordered by ``platoon_position`` (only periods in a platoon)."""
        out: dict[str, list[Period]] = {}
        for p in self.periods:
            if p.platoon:
                out.setdefault(p.platoon, []).append(p)
        return {k: sorted(v, key=lambda p: p.platoon_position) for k, v in out.items()}

    def save(self, path: str | Path) -> Path:
        """Write the package format: ``.parquet`` or ``.csv`` by the file's suffix. Refuses to overwrite."""
        path = Path(path)
        if path.exists():
            raise FileExistsError(f"{path}: exists; refusing to overwrite a dataset (remove it first)")
        path.parent.mkdir(parents=True, exist_ok=True)
        frame = self.to_frame()
        if path.suffix == ".parquet":
            frame.to_parquet(path, index=False)
        elif path.suffix == ".csv":
            # no float_format: pandas writes the shortest repr that reads back to the same double,
            # so epoch times (1.7e9 s) keep their tenths and the file loads again
            frame.to_csv(path, index=False)
        else:
            raise ValueError(f"{path}: unknown dataset suffix {path.suffix!r}; use .parquet or .csv")
        return path
