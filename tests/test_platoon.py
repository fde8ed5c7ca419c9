"""Platoon data (the optional platoon columns, data_synth platoons) and closed-loop replay against them."""

import numpy as np
import pandas as pd
import pytest
import torch

from carfollow.data import load_dataset
from carfollow.data.validate import DataError
from carfollow.models.idm import IDMPolicy
from carfollow.sim.scoring import score_policy
from carfollow.traffic.replay import replay_platoons
from data_synth import GeneratorConfig
from data_synth.platoon import PlatoonConfig, generate_platoons, write_platoons


@pytest.fixture(scope="module")
def platoon_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("platoons") / "p"
    write_platoons(GeneratorConfig(drivers=4, seed=3), PlatoonConfig(runs=3, calibration=2, seconds=40.0), out)
    return out


class ObservedAcceleration:
    """Replays each vehicle's recorded acceleration (a table indexed by the step): an oracle."""

    history = 1

    def __init__(self, acc):  # (n_vehicles_cells, T)
        self.acc = acc

    def initial_memory(self, batch_shape, like):
        return torch.zeros((), dtype=torch.long)

    def act(self, states, step):
        return self.acc[:, int(step)].reshape(states.shape[:2]).to(states.dtype), step + 1


def test_generated_platoons_are_chains(platoon_data):
    ds = load_dataset(platoon_data)
    platoons = ds.platoons()
    assert len(platoons) == 3
    for periods in platoons.values():
        assert [p.platoon_position for p in periods] == [1, 2, 3, 4]
        assert sorted(p.driver for p in periods) == ["D01", "D02", "D03", "D04"]
        for ahead, p in zip(periods, periods[1:]):
            np.testing.assert_array_equal(p.v_leader, ahead.v_follower)
        assert len({p.split for p in periods}) == 1
    # the same drivers as data_synth.generate draws for the seed
    table = pd.read_csv(platoon_data / "drivers.csv")
    _, drivers = generate_platoons(GeneratorConfig(drivers=4, seed=3), PlatoonConfig(runs=1, calibration=1, seconds=20))
    np.testing.assert_allclose(table["theta"], drivers["theta"], rtol=1e-5)


def test_platoon_columns_are_validated(platoon_data, tmp_path):
    frame = pd.read_parquet(platoon_data / "dataset.parquet")
    frame.drop(columns=["platoon_position"]).to_csv(tmp_path / "a.csv", index=False)
    with pytest.raises(DataError, match="needs column 'platoon_position'"):
        load_dataset(tmp_path / "a.csv")
    bad = frame.copy()
    bad.loc[bad["platoon_position"] == 2, "platoon_position"] = 5
    bad.to_csv(tmp_path / "b.csv", index=False)
    with pytest.raises(DataError, match=r"positions \[1, 3, 4, 5\]"):
        load_dataset(tmp_path / "b.csv")
    bad = frame.copy()
    bad["platoon_position"] = bad["platoon_position"].astype(float)
    bad.loc[0, "platoon_position"] = 0.5
    bad.to_csv(tmp_path / "c.csv", index=False)
    with pytest.raises(DataError, match="row 2: 0.5 is not a whole number"):
        load_dataset(tmp_path / "c.csv")
    bad = frame.copy()
    second = bad["platoon_position"] == 2
    bad.loc[second, "v_leader"] += 1.0
    bad.to_csv(tmp_path / "d.csv", index=False)
    with pytest.raises(DataError, match="v_leader of position 2"):
        load_dataset(tmp_path / "d.csv")


def test_replay_with_the_observed_accelerations_reproduces_the_platoon(platoon_data):
    # Closed loop is wired right: each car follows the *simulated* car ahead, and with every car's
    # recorded acceleration the simulated platoon is the observed one (Eq. 3 generated it).
    ds = load_dataset(platoon_data)
    platoons = list(ds.platoons().values())
    drivers = sorted(ds.drivers)
    T = len(platoons[0][0])
    # the replay stacks nothing here (one object per driver); cells are platoon-major, so each
    # driver's oracle holds its periods' accelerations in platoon order
    oracles = {d: ObservedAcceleration(torch.tensor(np.stack([q.a_follower for p in platoons for q in p
                                                                if q.driver == d]))) for d in drivers}
    res = replay_platoons(oracles, platoons)
    for d in drivers:
        assert res["closed"][d]["spacing_rmspe"] < 1e-9
        assert res["closed"][d]["speed_rmspe"] < 1e-9
        assert res["closed"][d]["periods"] == len(platoons)
    assert T == 401


def test_replay_scores_closed_and_open_loop(platoon_data):
    ds = load_dataset(platoon_data)
    platoons = list(ds.platoons().values())
    idm = {d: IDMPolicy(torch.tensor([[25.0, 1.2 + 0.1 * k, 1.2, 1.8, 4.0, 2.0]])) for k, d in enumerate(sorted(ds.drivers))}
    res = replay_platoons(idm, platoons)
    # open loop is the package's ordinary scoring of each driver's periods
    for d, pol in idm.items():
        periods = [q for p in platoons for q in p if q.driver == d]
        expected = score_policy(pol, periods, dtype=torch.float64)
        assert res["open"][d]["spacing_rmspe"] == pytest.approx(expected["spacing_rmspe"], rel=1e-9)
    # position 1 follows the observed leader in both, so closed = open there
    assert res["closed_by_position"][1]["spacing_rmspe"] == pytest.approx(res["open_by_position"][1]["spacing_rmspe"])
    # further back the closed loop differs (it follows simulated cars)
    assert res["closed_by_position"][4]["spacing_rmspe"] != pytest.approx(res["open_by_position"][4]["spacing_rmspe"])
    with pytest.raises(KeyError, match="no model for driver"):
        replay_platoons({d: p for d, p in list(idm.items())[:2]}, platoons)
