"""Adapters and validation: round trips, real NGSIM data, and clear errors on bad input."""

from pathlib import Path

import numpy as np
import pytest

from carfollow.data import DataError, Dataset, DataWarning, Period, ValidationOptions, load_dataset
from carfollow.data.source import trim

from .helpers import consistent_period

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
needs_ngsim = pytest.mark.skipif(not (SHARED / "ngsim_i80" / "manifest.csv").exists(), reason="no ../shared/data")


def native_frame(**changes):
    ds = Dataset([consistent_period("a", "p0"), consistent_period("a", "p1", split="validation", seed=1),
                  consistent_period("b", "p0", seed=2)])
    frame = ds.to_frame()
    for k, v in changes.items():
        frame[k] = v
    return frame


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_native_round_trip(tmp_path, suffix):
    ds = Dataset([consistent_period("a", "p0"), consistent_period("b", "p1", split="validation", seed=3)])
    path = ds.save(tmp_path / f"data{suffix}")
    back = load_dataset(path)
    assert back.drivers == ["a", "b"]
    assert [p.split for p in back] == ["calibration", "validation"]
    np.testing.assert_allclose(back.periods[1].spacing, ds.periods[1].spacing, rtol=1e-5)
    with pytest.raises(FileExistsError):
        ds.save(path)  # never overwrite what a user wrote


def test_missing_column_names_file_and_column(tmp_path):
    path = tmp_path / "d.csv"
    native_frame().drop(columns=["spacing"]).to_csv(path, index=False)
    with pytest.raises(DataError, match=r"d\.csv.*missing column.*spacing"):
        load_dataset(path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.csv"
    path.write_text("")
    with pytest.raises(DataError, match="empty"):
        load_dataset(path)
    path.write_text("driver,period,t,v_leader,v_follower,spacing\n")
    with pytest.raises(DataError, match="no rows"):
        load_dataset(path)


def test_nan_reports_row(tmp_path):
    frame = native_frame()
    frame.loc[7, "v_follower"] = np.nan
    path = tmp_path / "nan.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"nan\.csv, column 'v_follower', row 9"):  # header + 1-based
        load_dataset(path)


def test_negative_gap(tmp_path):
    frame = native_frame()
    frame.loc[250, "spacing"] = -1.0
    path = tmp_path / "neg.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"column 'spacing'.*<= 0"):
        load_dataset(path, options=ValidationOptions(consistency_tol=0))


def test_speed_out_of_range(tmp_path):
    frame = native_frame()
    frame.loc[3, "v_leader"] = 90.0
    path = tmp_path / "fast.parquet"
    frame.to_parquet(path)
    with pytest.raises(DataError, match=r"speed 90 m/s outside"):
        load_dataset(path)


def test_irregular_time_step_is_error_unless_resampling(tmp_path):
    frame = native_frame()
    g = frame[(frame.driver == "a") & (frame.period == "p0")].index
    frame.loc[g, "t"] = frame.loc[g, "t"] * 2  # 0.2 s steps
    path = tmp_path / "slow.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"time step 0.2 s where 0.1 s"):
        load_dataset(path)
    ds = load_dataset(path, options=ValidationOptions(resample=True, consistency_tol=0))
    assert len(ds.select("a").periods[0]) == 399  # 39.8 s at 0.1 s


def test_inconsistent_spacing_warns(tmp_path):
    frame = native_frame()
    frame["spacing"] = frame["spacing"] + np.linspace(0, 30, len(frame))
    path = tmp_path / "drift.csv"
    frame.to_csv(path, index=False)
    with pytest.warns(DataWarning, match="integral of relative speed"):
        load_dataset(path)


def test_unknown_split_label(tmp_path):
    frame = native_frame(split="train")
    path = tmp_path / "split.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError, match="'train' is not one of"):
        load_dataset(path)


def test_missing_split_is_drawn_per_driver(tmp_path):
    frame = native_frame().drop(columns=["split"])
    path = tmp_path / "nosplit.csv"
    frame.to_csv(path, index=False)
    ds = load_dataset(path)
    # 70 % per driver, rounded: driver a (2 periods) 1 + 1, driver b (1 period) round(0.7) = 1 + 0
    splits = {d: sorted(p.split for p in ds if p.driver == d) for d in ds.drivers}
    assert splits == {"a": ["calibration", "validation"], "b": ["calibration"]}
    # drawn from the fixed seed: the same split on every load
    assert [(p.driver, p.period, p.split) for p in load_dataset(path)] == [(p.driver, p.period, p.split) for p in ds]


def test_feet_read_as_metres_is_caught(tmp_path):
    # Plausible SI data, then the same numbers in feet presented as metres.
    rng = np.random.default_rng(1)
    periods = []
    for i in range(6):
        n = 600
        t = np.arange(n)
        vl = np.clip(8 + 7 * np.sin(t / 60 + i) + rng.normal(0, 0.05, n), 0, None)
        v = np.clip(np.concatenate([[vl[0]], vl[:-1]]) * 0.98, 0, None)
        a = np.gradient(v, 0.1) + rng.normal(0, 1.2, n)
        periods.append(Period("d", f"p{i}", "calibration", vl, v, 3 + 1.5 * v, a_follower=a))
    ds = Dataset(periods)
    frame = ds.to_frame()
    ok = tmp_path / "si.csv"
    frame.to_csv(ok, index=False)
    load_dataset(ok, options=ValidationOptions(consistency_tol=0))
    feet = frame.copy()
    for c in ("v_leader", "v_follower", "spacing"):
        feet[c] = feet[c] / 0.3048
    bad = tmp_path / "feet.csv"
    feet.to_csv(bad, index=False)
    with pytest.raises(DataError, match="feet"):
        load_dataset(bad, options=ValidationOptions(consistency_tol=0))


def test_trim_keeps_the_70_30_ratio():
    periods = [consistent_period("a", f"c{i}", n=20) for i in range(10)]
    periods += [consistent_period("a", f"v{i}", n=20, split="validation") for i in range(5)]
    ds = trim(Dataset(periods), max_periods=7)
    assert sum(p.split == "calibration" for p in ds) == 7
    assert sum(p.split == "validation" for p in ds) == 3


@needs_ngsim
def test_ngsim_i80_loads_in_si_units():
    ds = load_dataset(SHARED / "ngsim_i80")
    assert len(ds) == 120 and len(ds.drivers) == 120
    assert sum(p.split == "calibration" for p in ds) == 100
    v = np.concatenate([p.v_follower for p in ds])
    s = np.concatenate([p.spacing for p in ds])
    assert 14 < v.max() < 17  # 0-15.8 m/s per the data README
    assert 0.3 < s.min() and s.max() < 51  # gap 0.39-49.9 m
    assert ds.periods[0].source.endswith(".csv")


@needs_ngsim
def test_transfollower_loads():
    ds = load_dataset(SHARED / "ngsim_transfollower", allow_pickle=True)
    assert len(ds) == 403
    assert sum(p.split == "calibration" for p in ds) == 201
    p = ds.periods[0]
    assert p.v_follower.min() >= 5 - 1e-9
    assert abs(ds.minutes - 160) < 2


@needs_ngsim
def test_ngsim_folder_read_as_native_fails_loudly(tmp_path):
    csv = sorted((SHARED / "ngsim_i80" / "train").glob("*.csv"))[0]
    with pytest.raises(DataError, match="missing column"):
        load_dataset(csv)


def test_transfollower_bad_shape(tmp_path):
    path = tmp_path / "val_bad.npy"
    arr = np.empty(1, dtype=object)
    arr[0] = np.ones((20, 3))
    np.save(path, arr, allow_pickle=True)
    with pytest.raises(DataError, match="event 0: shape"):
        load_dataset(path, allow_pickle=True)
