"""The 3 s window variants (issue 27): DDPGv-H30 and NNaRT-H30 are their 1 s models with only the
window changed, and they train through the entry point on a custom file into policies that read
all 30 states."""

from __future__ import annotations

import pytest
import torch

from carfollow.data.dataset import Dataset
from carfollow.models import load_policy
from carfollow.train import run

from .helpers import TINY_DDPG, compose_custom, make_periods

TINY = {"ddpg_v_h30": ["model.episodes=2", *TINY_DDPG],
        "nna_rt_h30": ["model.epochs=3", "model.hidden=4"]}
ONE_SECOND = {"ddpg_v_h30": "ddpg_vrt", "nna_rt_h30": "nna_rt"}


@pytest.mark.parametrize("name", ["ddpg_v_h30", "nna_rt_h30"])
def test_window_variant_differs_only_in_its_window_and_trains_on_a_custom_file(name, tmp_path):
    path = Dataset(make_periods("a", 4, 2, 60, 1)).save(tmp_path / "mine.csv")
    cfg = compose_custom(path, tmp_path / "runs", f"model={name}", *TINY[name])
    base = compose_custom(path, tmp_path / "runs", f"model={ONE_SECOND[name]}", *TINY[name])
    mine, theirs = dict(cfg.model), dict(base.model)
    assert {k for k in mine if mine[k] != theirs[k]} == {"name", "history"}
    assert cfg.model.history == 30 and base.model.history == 10

    result = run(cfg, tmp_path / "job")
    assert result["drivers"]["a"]["validation"]["periods"] == 2
    policy = load_policy(result["checkpoints"]["a"])
    assert policy.history == 30
    # the oldest state of the window reaches the action: the window is not cut to the 1 s one
    window = torch.tensor([10.0, 0.5, 20.0]) + 0.1 * torch.randn(30, 3, generator=torch.Generator().manual_seed(0))
    older = window.clone()
    older[0] += torch.tensor([3.0, -2.0, 10.0])  # only the state 2.9 s back differs
    states = torch.stack([window, older]).unsqueeze(0)  # (M=1, P=2, 30, 3), the simulator's call
    with torch.no_grad():
        a, b = policy.act(states, policy.initial_memory(states.shape[:2], states))[0][0]
    assert a != b
