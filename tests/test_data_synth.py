"""The synthetic data generator (data_synth) and the paper's car-following filter."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

from carfollow.data import load_dataset
from carfollow.data.radar_filter import FilterOptions, extract_periods, segments
from carfollow.data.validate import kinematic_mismatch
from data_synth.__main__ import main as synth_main
from data_synth.driver import STYLE_PARAMS, DriverBank, draw_driver
from data_synth.generate import GeneratorConfig, generate

SMALL = {"drivers": 4, "periods": 10, "calibration": 7, "trip_seconds": 600.0}


@pytest.fixture(scope="module")
def small():
    return generate(GeneratorConfig(seed=0, **SMALL), progress=False)


# --- the car-following filter on a hand-made radar log ---------------------------------------
def _block(n, tid, t0, long_dist=30.0, lat=0.0):
    t = t0 + 0.1 * np.arange(n)
    return pd.DataFrame({
        "time": t, "target_id": tid, "long_dist": np.full(n, long_dist, dtype=float),
        "lat_dist": np.full(n, lat, dtype=float), "rel_speed": np.full(n, 0.5),
        "own_speed": np.full(n, 10.0), "own_acc": np.full(n, 0.2),
    })


def _handmade_log():
    parts, t = [], 0.0

    def add(df):
        nonlocal t
        parts.append(df)
        t = float(df["time"].iloc[-1]) + 0.1

    add(_block(200, 1, t))                      # A: 19.9 s, kept whole
    b = _block(400, 2, t)                       # B: same id, 1 s at 130 m splits it
    b.loc[150:159, "long_dist"] = 130.0         #    -> 14.9 s (dropped) + 23.9 s (kept)
    add(b)
    c = _block(400, 3, t)                       # C: 1 s with lateral 3 m splits it
    c.loc[200:209, "lat_dist"] = -3.0           #    -> 19.9 s + 18.9 s, both kept
    add(c)
    add(_block(100, 4, t))                      # D: 9.9 s, too short
    none = _block(50, -1, t)                    # no target
    none[["long_dist", "lat_dist", "rel_speed"]] = np.nan
    add(none)
    add(_block(151, 5, t))                      # E: exactly 15.0 s: not > 15, dropped
    add(_block(152, 6, t))                      # F: 15.1 s, kept
    g = _block(300, 7, t)                       # G: a 1 s hole in the log splits it into 2 x 14.9 s
    g.loc[150:, "time"] += 1.0
    add(g)
    add(_block(200, 8, t, long_dist=125.0))     # H: free flow (> 120 m), dropped
    return pd.concat(parts, ignore_index=True)


def test_filter_splits_and_drops():
    log = _handmade_log()
    segs = segments(log)
    durations = [round(float(log["time"].iloc[e - 1] - log["time"].iloc[s]), 1) for s, e in segs]
    ids = [int(log["target_id"].iloc[s]) for s, _ in segs]
    assert ids == [1, 2, 3, 3, 6]
    assert durations == [19.9, 23.9, 19.9, 18.9, 15.1]
    for s, e in segs:  # every kept run has one target id and only following samples
        assert log["target_id"].iloc[s:e].nunique() == 1
        assert (log["long_dist"].iloc[s:e] < 120).all() and (log["lat_dist"].iloc[s:e].abs() < 2.5).all()


def test_filter_thresholds_are_parameters():
    log = _handmade_log()
    loose = segments(log, FilterOptions(max_long_dist=200.0, max_lat_dist=5.0, min_duration=10.0))
    ids = [int(log["target_id"].iloc[s]) for s, _ in loose]
    assert ids == [1, 2, 3, 5, 6, 7, 7, 8]  # B and C no longer split, D still < 10 s
    strict = segments(log, FilterOptions(min_duration=20.0))
    assert [int(log["target_id"].iloc[s]) for s, _ in strict] == [2]


def test_extract_periods_builds_periods():
    log = _handmade_log()
    periods = extract_periods(log, "drv", prefix="x-")
    assert [p.period for p in periods] == ["x-0000", "x-0001", "x-0002", "x-0003", "x-0004"]
    p = periods[0]
    assert p.driver == "drv" and len(p) == 200 and p.t0 == 0.0
    np.testing.assert_allclose(p.v_leader, 10.5)  # own speed + relative speed
    np.testing.assert_allclose(p.spacing, 30.0)
    np.testing.assert_allclose(p.a_follower, 0.2)
    no_acc = extract_periods(log.drop(columns="own_acc"), "drv")
    assert no_acc[0].a_follower is None


def test_filter_requires_columns():
    with pytest.raises(ValueError, match="lat_dist"):
        segments(pd.DataFrame({"time": [0.0], "target_id": [1], "long_dist": [1.0]}))


# --- the driver model ---------------------------------------------------------------------
def test_driver_equilibrium_is_gipps():
    rng = np.random.default_rng(0)
    d = draw_driver(rng, "D1", "conservative")
    bank = DriverBank([d], rng)
    v = np.array([12.0])
    g_eq = d.s0 + 1.5 * d.theta * v
    a_eq = bank.desired(g_eq, v, v, np.zeros(1))
    assert abs(a_eq[0]) < 1e-6  # standing still relative to the leader at s0 + 1.5 theta v
    assert bank.desired(g_eq - 3, v, v, np.zeros(1))[0] < -0.1  # too close: brake
    assert bank.desired(g_eq + 20, v, v, np.zeros(1))[0] > 0.1  # too far: close in
    assert bank.desired(np.array([300.0]), np.array([0.0]), np.array([30.0]))[0] > 0  # free road


def test_styles_differ_in_the_expected_direction():
    a, c = STYLE_PARAMS["aggressive"], STYLE_PARAMS["conservative"]
    assert a["theta"][0] < c["theta"][0] and a["s0"][0] < c["s0"][0]
    assert a["a_max"][0] > c["a_max"][0]
    assert 0.5 <= a["tau_r"][0] <= 1.5 and 0.5 <= c["tau_r"][0] <= 1.5


# --- the generator ------------------------------------------------------------------------
def test_generate_shapes_and_splits(small):
    ds, drivers = small
    assert len(ds.drivers) == 4 and len(ds) == 40
    for d in ds.drivers:
        sub = ds.select(d)
        assert len(sub.select(split="calibration")) == 7 and len(sub.select(split="validation")) == 3
    assert set(drivers["style"]) <= {"aggressive", "conservative"}
    assert {"driver", "style", "tau_r", "theta", "s0", "a_max", "b", "V0"} <= set(drivers.columns)
    for p in ds:
        assert len(p) * 0.1 > 15.0
        assert (p.spacing > 0).all() and (p.v_follower >= 0).all() and (p.v_leader >= 0).all()
        np.testing.assert_allclose(np.diff(p.v_follower) / 0.1, p.a_follower[:-1], atol=1e-9)
        assert kinematic_mismatch(p) < 1e-6


def test_generate_is_deterministic(small):
    ds, drivers = small
    again, drivers2 = generate(GeneratorConfig(seed=0, **SMALL), progress=False)
    pd.testing.assert_frame_equal(ds.to_frame(), again.to_frame())
    pd.testing.assert_frame_equal(drivers, drivers2)
    other, _ = generate(GeneratorConfig(seed=1, **SMALL), progress=False)
    f0, f1 = ds.to_frame(), other.to_frame()
    assert len(f0) != len(f1) or not np.allclose(f0["spacing"], f1["spacing"])


def test_cli_writes_loadable_dataset(tmp_path):
    out = tmp_path / "synth"
    argv = ["--out", str(out), "--seed", "3", "--drivers", "4", "--periods", "10", "--calibration", "7",
            "--trip-seconds", "600", "--quiet"]
    assert synth_main(argv) == 0
    assert (out / "dataset.parquet").exists() and (out / "drivers.csv").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no DataWarning (kinematic consistency, units)
        ds = load_dataset(out)
    assert len(ds) == 40 and ds.meta["format"] == "native"
    assert {p.split for p in ds} == {"calibration", "validation"}
    first = pd.read_parquet(out / "dataset.parquet")
    # refuses to overwrite a non-empty folder, unless forced; forcing gives the same bytes' content
    assert synth_main(argv) == 2
    assert synth_main(argv + ["--force"]) == 0
    pd.testing.assert_frame_equal(first, pd.read_parquet(out / "dataset.parquet"))


@pytest.mark.slow
def test_full_default_dataset_matches_table1():
    from carfollow import stats

    # its time is not asserted here: speed belongs to benchmarks, not to unit tests (a loaded
    # machine took 76-101 s)
    ds, drivers = generate(GeneratorConfig(seed=0), progress=False)
    assert len(ds.drivers) == 20 and len(ds) == 2000
    assert 827 * 0.9 <= ds.minutes <= 827 * 1.1
    truth = dict(zip(drivers["driver"], drivers["style"]))
    table = stats.table1(ds, truth)
    paper = {"gap": 17.53, "speed": 9.99, "abs_rel_speed": 0.78, "time_gap": 1.94, "abs_acc": 0.34}
    for key, value in paper.items():
        assert abs(table["all"][key] / value - 1) <= 0.10, (key, table["all"][key], value)
    assert 0.005 <= table["all"]["stopped_fraction"] <= 0.03
    assert table["aggressive"]["gap"] < table["conservative"]["gap"]
    assert table["aggressive"]["time_gap"] < table["conservative"]["time_gap"]
    assert 60 <= table["all"]["gap_max"] <= 120 and 22 <= table["all"]["speed_max"] <= 32
    assert -4.5 <= table["all"]["acc_min"] and table["all"]["acc_max"] <= 3.5
    assert table["all"]["gap_min"] > 0
    ari = stats.adjusted_rand(stats.kmeans_styles(ds), truth)
    assert ari >= 0.8
