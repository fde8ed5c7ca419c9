"""Dict-of-arrays event files (.npy pickled dicts, .mat): read where the layout is unambiguous
(key ``states``, T x 4 in TransFollower's column order), a DataError naming the file and its keys
otherwise, and pickles only with allow_pickle (off by default: unpickling runs the file's code)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from carfollow.data import load_dataset
from carfollow.data.validate import DataError


def event(seed: int, length: int = 50) -> np.ndarray:
    """T x 4: spacing (m), follower speed (m/s), relative speed = leader - follower (m/s), leader speed (m/s)."""
    rng = np.random.default_rng(seed)
    t = np.arange(length) * 0.1
    vl = 12 + np.sin(0.5 * t + rng.uniform(0, 6))
    vf = np.concatenate([np.full(8, vl[0]), vl[:-8]])
    gap = rng.uniform(15, 20) + np.cumsum(vl - vf) * 0.1
    return np.stack([gap, vf, vl - vf, vl], axis=1)


def save_dict(path, payload):
    np.save(path, np.array(payload, dtype=object), allow_pickle=True)
    return path


def test_pickled_dict_with_states_reads_in_transfollower_column_order(tmp_path):
    events = [event(0), event(1, 40)]
    path = save_dict(tmp_path / "test_mine.npy", {"states": events, "actions": [np.zeros(50), np.zeros(40)]})
    ds = load_dataset(path, allow_pickle=True)
    assert len(ds) == 2 and {p.split for p in ds} == {"validation"}  # test* -> validation
    p = ds.periods[1]
    np.testing.assert_array_equal(p.spacing, events[1][:, 0])
    np.testing.assert_array_equal(p.v_follower, events[1][:, 1])
    np.testing.assert_array_equal(p.v_leader, events[1][:, 3])


def test_numeric_block_under_states_and_random_split_of_unnamed_files(tmp_path):
    block = np.stack([event(i) for i in range(10)])
    path = save_dict(tmp_path / "highway.npy", {"states": block})
    ds = load_dataset(path, allow_pickle=True)
    assert sum(p.split == "calibration" for p in ds) == 7
    other = load_dataset(path, split_seed=3, calibration_fraction=0.5, allow_pickle=True)
    assert sum(p.split == "calibration" for p in other) == 5


def test_dict_without_states_names_the_file_and_its_keys(tmp_path):
    path = save_dict(tmp_path / "val_x.npy", {"gap": np.ones(5), "speed": np.ones(5)})
    with pytest.raises(DataError, match=r"val_x\.npy.*keys \['gap', 'speed'\].*'states'"):
        load_dataset(path, allow_pickle=True)
    bad = save_dict(tmp_path / "val_y.npy", {"states": np.ones(5)})
    with pytest.raises(DataError, match=r"val_y\.npy: key 'states' has shape \(5,\)"):
        load_dataset(bad, allow_pickle=True)
    text = tmp_path / "val_z.npy"
    np.save(text, np.array("hello", dtype=object), allow_pickle=True)
    with pytest.raises(DataError, match=r"val_z\.npy: holds one pickled str"):
        load_dataset(text, allow_pickle=True)


def test_mat_files_cell_arrays_and_missing_keys(tmp_path):
    cells = np.empty((1, 3), dtype=object)
    for i in range(3):
        cells[0, i] = event(i, 30 + 5 * i)
    path = tmp_path / "val_ngsim.mat"
    scipy.io.savemat(path, {"states": cells, "meta": np.ones(2)})
    ds = load_dataset(path)
    assert len(ds) == 3 and [len(p) for p in ds] == [30, 35, 40]
    np.testing.assert_allclose(ds.periods[2].v_leader, event(2, 40)[:, 3])
    other = tmp_path / "val_other.mat"
    scipy.io.savemat(other, {"gap": np.ones((3, 3))})
    with pytest.raises(DataError, match=r"val_other\.mat.*keys \['gap'\]"):
        load_dataset(other)
    junk = tmp_path / "val_junk.mat"
    junk.write_bytes(b"not a mat file at all")
    with pytest.raises(DataError, match=r"val_junk\.mat: not a readable \.mat file"):
        load_dataset(junk)


class Payload:
    """Unpickling this runs ``open(marker, "w")``: what a hostile event file would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_pickles_are_refused_by_default_and_run_no_code(tmp_path):
    path = save_dict(tmp_path / "val_p.npy", {"states": [event(0)]})
    with pytest.raises(DataError, match=r"val_p\.npy: holds pickled Python objects.*data\.allow_pickle=true"):
        load_dataset(path)
    with pytest.raises(DataError, match=r"val_p\.npy: holds pickled Python objects"):
        load_dataset(path, allow_pickle=False)
    marker = tmp_path / "pwned"
    hostile = save_dict(tmp_path / "val_h.npy", {"states": Payload(marker)})
    with pytest.raises(DataError, match="holds pickled Python objects"):
        load_dataset(hostile)
    assert not marker.exists(), "loading a pickled .npy without the opt-in ran its code"
    with pytest.raises(DataError):  # the opt-in does run it (numpy's warning is real): only for trusted files
        load_dataset(hostile, allow_pickle=True)
    assert marker.exists()
    numeric = tmp_path / "val_n.npy"
    np.save(numeric, np.stack([event(0), event(1)]))
    assert len(load_dataset(numeric, allow_pickle=False)) == 2  # numeric arrays never unpickle
