"""The one selection protocol: every kind that selects or stops early chooses on the same held-out
slice of the calibration periods (never validation), whatever the seed; and DDPG really learns."""

from __future__ import annotations

import numpy as np
import pytest

from carfollow.data.dataset import Dataset, Period
from carfollow.models import FitTask, calibrate_ga, get_kind, nna, rnn
from carfollow.models.ddpg import BatchTrainer, DDPGConfig
from carfollow.models.idm import IDMConfig
from carfollow.models.nna import NNaConfig
from carfollow.models.rnn import RNNConfig
from carfollow.models.selection import holdout_count, selection_split

from .helpers import make_periods


@pytest.fixture(scope="module")
def data() -> Dataset:
    # validation periods first in data order, so that a slice taken from all periods would catch them
    periods = make_periods("a", 7, 3, 30, 1) + make_periods("b", 5, 2, 30, 2)
    return Dataset(sorted(periods, key=lambda p: p.split != "validation"))


class Seen(Exception):
    """Raised by the stand-ins below once they have recorded what a fitter was handed."""


def task(cfg, data, seed, tmp_path, holdout=0.3):
    return FitTask(model=cfg, data=data, drivers=["a", "b"], seed=seed, out_dir=tmp_path / f"s{seed}",
                   log_dir=tmp_path / f"s{seed}" / "tb", progress=False, selection_holdout=holdout)


def seen_by_every_kind(data, seed, tmp_path, monkeypatch) -> dict[str, dict[str, tuple[list, list]]]:
    """kind -> driver -> (periods it trains on, periods it selects / stops early on)."""
    seen: dict[str, dict] = {}

    def nets(kind):
        def record(groups, seeds, cfg, progress=False, writers=None, desc="", holdouts=None, device="cpu"):
            seen[kind] = {d: ([p.period for p in g], [p.period for p in h])
                          for d, g, h in zip(["a", "b"], groups, holdouts)}
            raise Seen
        return record

    monkeypatch.setattr(nna, "train_nets", nets("nna"))
    monkeypatch.setattr(rnn, "train_rnns", nets("rnn"))
    fitted_on = {}
    monkeypatch.setattr(calibrate_ga, "calibrate", lambda periods, cfg, seed, *a, **k: (
        fitted_on.setdefault("idm", []).append([p.period for p in periods]) or (None, [])))

    def pick(runs, holdout, cfg, device="cpu"):
        d = len(seen.setdefault("idm", {}))
        seen["idm"]["ab"[d]] = (fitted_on["idm"][d], [p.period for p in holdout])
        raise Seen

    monkeypatch.setattr(calibrate_ga, "pick_run", pick)

    def ddpg_run(self, resume=True):
        seen["ddpg"] = {a.driver: ([p.period for p in a.train], [p.period for p in a.holdout]) for a in self.agents}
        raise Seen

    monkeypatch.setattr(BatchTrainer, "run", ddpg_run)
    for kind, cfg in (("nna", NNaConfig()), ("rnn", RNNConfig()), ("ddpg", DDPGConfig(episodes=1)),
                      ("idm", IDMConfig(runs=2))):
        for _ in range(2 if kind == "idm" else 1):  # the IDM stand-in stops after each driver
            with pytest.raises(Seen):
                t = task(cfg, data, seed, tmp_path)
                if kind == "idm":
                    t.drivers = [d for d in ["a", "b"] if d not in seen.get("idm", {})]
                get_kind(kind).fit(t)
    return seen


def test_every_kind_selects_on_the_same_slice_for_every_seed_and_never_on_validation(data, tmp_path, monkeypatch):
    runs = [seen_by_every_kind(data, seed, tmp_path / str(seed), monkeypatch) for seed in (0, 7)]
    validation = {p.period for p in data.select(split="validation").periods}
    expected = {}
    for d in ("a", "b"):
        cal = data.select(d, split="calibration").periods
        n = holdout_count(len(cal), 0.3)
        expected[d] = ([p.period for p in cal[:-n]], [p.period for p in cal[-n:]])
    assert expected["a"][1] == ["a-5", "a-6"] and expected["b"][1] == ["b-3", "b-4"]  # round(0.3 n)
    for seen in runs:
        assert set(seen) == {"ddpg", "nna", "rnn", "idm"}
        for kind, per_driver in seen.items():
            assert per_driver == expected, kind
            for fit_on, select_on in per_driver.values():
                assert not (set(fit_on) | set(select_on)) & validation, kind
                assert not set(fit_on) & set(select_on), kind


def test_slice_helper_rejects_validation_periods_and_bad_fractions(data):
    with pytest.raises(ValueError, match="validation period"):
        selection_split(data.select("a").periods, 0.2)
    with pytest.raises(ValueError, match="selection_holdout"):
        selection_split(data.select("a", split="calibration").periods, 1.0)
    assert [holdout_count(n, 0.15) for n in (1, 2, 7, 21, 70)] == [0, 1, 1, 3, 10]
    one = data.select("a", split="calibration").periods[:1]
    assert selection_split(one, 0.15) == (one, [])


def test_seed_free_kinds_are_marked_and_seeded_kinds_batch_seeds():
    assert not get_kind("loess").uses_seed and not get_kind("zero").uses_seed
    for kind in ("ddpg", "nna", "rnn"):
        assert get_kind(kind).uses_seed and get_kind(kind).fit_many is not None
    assert get_kind("idm").uses_seed


def learning_data() -> Dataset:
    """One driver who keeps a 1.2 s time gap behind a leader whose speed swings +-1.5 m/s; zero
    acceleration (the follower holding its initial speed) drifts from it by some 70 % in spacing."""
    rng = np.random.default_rng(4)
    periods = []
    for i in range(6):
        t = np.arange(200) * 0.1
        vl = 12 + 1.5 * np.sin(0.2 * t + rng.uniform(0, 6))
        v, s = [vl[0]], [1.2 * vl[0] + 4]
        for k in range(len(t) - 1):
            a = np.clip(0.4 * (s[-1] - 1.2 * v[-1] - 4) + 0.8 * (vl[k] - v[-1]), -3, 3)
            s.append(s[-1] + 0.1 * (vl[k] - v[-1]) - 0.005 * a)
            v.append(max(v[-1] + 0.1 * a, 0.0))
        periods.append(Period("d", f"d-{i}", "calibration" if i < 4 else "validation", vl, np.array(v), np.array(s)))
    return Dataset(periods)


def test_ddpgv_learns_to_beat_zero_and_its_untrained_actor(tmp_path):
    """Table 2 settings but a short warm-up: 5 episodes of 3 training periods (one held out)."""
    cfg = DDPGConfig(name="ddpg_v", reward="speed", episodes=5, replay_start=200, batch_size=64, buffer_size=5000)
    tr = BatchTrainer(cfg, ["d"], learning_data(), 0, tmp_path / "state.pt", progress=False, holdout=0.25)
    tr.run(resume=False)
    zero = tr.reference["zero"]["validation"][0]["spacing_rmspe"]
    untrained = tr.reference["initial"]["validation"][0]["spacing_rmspe"]
    kept = tr.history[0][tr.choices(0)["honest"] - 1]["validation"]["spacing_rmspe"]
    last = tr.history[0][-1]["validation"]["spacing_rmspe"]
    assert zero > 0.5 and untrained > 0.5  # the yardsticks are far off
    assert kept < 0.5 * min(zero, untrained), (kept, zero, untrained)
    assert last < 0.5 * min(zero, untrained), (last, zero, untrained)
