"""Table 1, k-means driving styles, Figure 3 and the describe CLI."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from carfollow import stats
from carfollow.data import Dataset, Period
from carfollow.describe import main as describe_main

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TABLE_KEYS = {"gap", "speed", "abs_rel_speed", "time_gap", "abs_acc", "stopped_fraction"}


def tiny() -> Dataset:
    a = Period("A", "A-1", "calibration", v_leader=np.array([0.0, 3.0, 9.0, 12.0]),
               v_follower=np.array([0.0, 2.0, 10.0, 10.0]), spacing=np.array([2.0, 4.0, 20.0, 25.0]),
               a_follower=np.array([1.0, 2.0, 0.0, -1.0]))
    b = Period("B", "B-1", "validation", v_leader=np.array([5.0, 5.0]), v_follower=np.array([5.0, 5.0]),
               spacing=np.array([10.0, 10.0]))
    return Dataset([a, b])


def test_table1_by_hand():
    t = stats.table1(tiny(), {"A": "aggressive", "B": "conservative"})
    a = t["aggressive"]
    assert a["gap"] == pytest.approx(12.75) and a["gap_min"] == 2 and a["gap_max"] == 25
    assert a["speed"] == pytest.approx(5.5) and a["speed_min"] == 0 and a["speed_max"] == 10
    assert a["abs_rel_speed"] == pytest.approx(1.0)
    assert a["rel_speed_min"] == -1 and a["rel_speed_max"] == 2
    # time gap on samples faster than 1 m/s: 4/2, 20/10, 25/10
    assert a["time_gap"] == pytest.approx(6.5 / 3) and a["time_gap_min"] == 2 and a["time_gap_max"] == 2.5
    assert a["abs_acc"] == pytest.approx(1.0) and a["acc_min"] == -1 and a["acc_max"] == 2
    assert a["stopped_fraction"] == pytest.approx(0.25)
    assert a["n_drivers"] == 1 and a["n_periods"] == 1 and a["n_samples"] == 4
    c = t["conservative"]
    assert c["gap"] == 10 and c["time_gap"] == 2 and c["abs_acc"] == 0  # acceleration from speed
    al = t["all"]
    assert al["gap"] == pytest.approx(71 / 6) and al["speed"] == pytest.approx(32 / 6)
    assert al["abs_rel_speed"] == pytest.approx(4 / 6) and al["time_gap"] == pytest.approx(10.5 / 5)
    assert al["abs_acc"] == pytest.approx(4 / 6) and al["stopped_fraction"] == pytest.approx(1 / 6)
    assert al["minutes"] == pytest.approx(6 * 0.1 / 60)
    assert TABLE_KEYS <= set(al)


def test_table1_thresholds_and_empty_style():
    t = stats.table1(tiny(), {"A": "aggressive", "B": "aggressive"}, stop_speed=3.0, min_speed_time_gap=5.0)
    assert t["all"]["stopped_fraction"] == pytest.approx(2 / 6)
    assert t["all"]["time_gap"] == pytest.approx((2 + 2.5) / 2)  # speeds strictly above 5 m/s only
    assert t["conservative"]["n_drivers"] == 0 and t["conservative"]["gap"] is None


def _driver(name: str, gap: float, rng: np.random.Generator, n: int = 3, T: int = 200) -> list[Period]:
    """Smooth, plausible periods: speed around 10 m/s, gap around ``gap``."""
    periods = []
    t = np.arange(T) * 0.1
    for k in range(n):
        v = 10 + rng.normal(0, 0.3) + np.sin(t / 3 + rng.uniform(0, 6))
        dv = gap / 30 * np.sin(t / 2 + rng.uniform(0, 6))  # a style shows in gap and in dv
        s = gap * (1 + 0.05 * rng.standard_normal()) + np.concatenate([[0], np.cumsum((dv[1:] + dv[:-1]) / 2 * 0.1)])
        periods.append(Period(name, f"{name}-{k}", "calibration", v_leader=v + dv, v_follower=v, spacing=s))
    return periods


def test_kmeans_shorter_gap_is_aggressive():
    rng = np.random.default_rng(1)
    periods = []
    for i in range(4):
        periods += _driver(f"close{i}", 10.0, rng)
        periods += _driver(f"far{i}", 30.0, rng)
    ds = Dataset(periods)
    feats = stats.driver_features(ds)
    assert list(feats.columns) == list(stats.FEATURES) and len(feats) == 8
    styles = stats.kmeans_styles(ds)
    assert all(styles[f"close{i}"] == "aggressive" for i in range(4))
    assert all(styles[f"far{i}"] == "conservative" for i in range(4))
    assert stats.kmeans_styles(ds) == styles  # fixed random_state
    truth = {d: ("aggressive" if d.startswith("close") else "conservative") for d in styles}
    assert stats.adjusted_rand(styles, truth) == pytest.approx(1.0)


def test_kmeans_single_driver_warns():
    ds = tiny().select("A")
    with pytest.warns(stats.StyleWarning):
        styles = stats.kmeans_styles(ds)
    assert styles == {"A": "conservative"}


def test_figure3_writes_png(tmp_path):
    out = stats.figure3(tiny(), {"A": "aggressive", "B": "conservative"}, tmp_path / "fig" / "f3.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    from data_synth.__main__ import main as synth_main

    out = tmp_path_factory.mktemp("describe") / "synth"
    assert synth_main(["--out", str(out), "--seed", "0", "--drivers", "4", "--periods", "10",
                       "--calibration", "7", "--trip-seconds", "600", "--quiet"]) == 0
    return out


def test_describe_json(synth_dir, capsys, tmp_path):
    fig = tmp_path / "f3.png"
    assert describe_main([str(synth_dir), "--json", "--figure", str(fig)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["n_drivers"] == 4 and result["n_periods"] == 40 and result["minutes"] > 10
    assert set(result["table1"]) == {"all", "aggressive", "conservative"}
    for row in result["table1"].values():
        assert TABLE_KEYS <= set(row)
        assert {"gap_min", "gap_max", "rel_speed_min", "acc_max", "time_gap_max"} <= set(row)
    # the styles are k-means on this dataset's features, the ARI is against drivers.csv's true styles
    from carfollow.data import load_dataset

    styles = stats.kmeans_styles(load_dataset(synth_dir))
    assert result["styles"] == styles and set(styles) == {"D01", "D02", "D03", "D04"}
    truth = stats.true_styles(synth_dir)
    assert result["ari"] == pytest.approx(stats.adjusted_rand(styles, truth))
    # and that ARI is sklearn's on the labels, independent of their names
    from sklearn.metrics import adjusted_rand_score

    names = {"aggressive": 0, "conservative": 1}
    flipped = [1 - names[styles[d]] for d in sorted(truth)]
    assert result["ari"] == pytest.approx(adjusted_rand_score([truth[d] for d in sorted(truth)], flipped))
    assert fig.exists()


def test_describe_text_and_single_driver(tmp_path, capsys):
    path = tmp_path / "one.csv"
    Dataset(_driver("solo", 15.0, np.random.default_rng(0))).save(path)
    assert describe_main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "1 drivers" in out and "gap (m)" in out and "warning:" in out
    assert describe_main([str(tmp_path / "missing.parquet")]) == 2


@pytest.mark.ngsim
@pytest.mark.parametrize("name,n", [("ngsim_i80", 120), ("ngsim_transfollower", 403)])
def test_describe_ngsim(name, n, capsys):
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"{path} not available")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert describe_main([str(path), "--json", *(["--allow-pickle"] if name == "ngsim_transfollower" else [])]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["n_drivers"] == n and result["n_periods"] == n
    assert result["table1"]["aggressive"]["gap"] < result["table1"]["conservative"]["gap"]
    assert "ari" not in result
