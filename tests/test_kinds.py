"""What the built-in kinds declare of themselves (carfollow/models/registry.py ModelKind), which
the pipeline reads instead of testing kind names."""

import dataclasses

import pytest
import torch

from carfollow.config import default_models, per_driver_kinds
from carfollow.models import BUILTIN, KINDS, all_kinds, get_kind, register
from carfollow.models.idm import IDMPolicy
from carfollow.models.registry import kind_of_policy, label, reaction_time_pairs
from carfollow.models.stacking import stack


def test_the_paper_run_and_its_job_layout_follow_the_declarations():
    assert default_models() == ["ddpg_s", "ddpg_v", "ddpg_vrt", "ddpg_srt", "idm", "rnn", "loess", "nna", "nna_rt"]
    assert per_driver_kinds() == ["idm", "loess"]
    assert reaction_time_pairs() == [("ddpg_srt", "ddpg_s"), ("nna_rt", "nna")]
    assert [label(m) for m in default_models()] == ["DDPGs", "DDPGv", "DDPGvRT", "DDPGsRT", "IDM", "RNN", "Loess",
                                                    "NNa", "NNaRT"]
    assert label("not_a_model") == "not_a_model"
    assert [k.kind for k in all_kinds()][:len(BUILTIN)] == BUILTIN
    assert [k.kind for k in all_kinds() if k.adaptive] == ["ddpg"] == [k.kind for k in all_kinds() if k.episodic]
    assert get_kind("zero").reference == "zero_acceleration"


def test_every_builtin_kind_but_zero_says_how_its_policies_stack():
    stacks = {k.kind for k in all_kinds() if k.stack is not None and k.policy is not None}
    assert stacks == set(BUILTIN) - {"zero"}


def test_stacking_asks_the_kind_of_the_policies():
    a, b = (IDMPolicy(torch.tensor([[30.0, 1.5, 1.0, 1.5, 4.0, 2.0]], dtype=torch.float64) * s, 0.1, 9.0)
            for s in (1.0, 1.1))
    assert kind_of_policy(a).kind == "idm"
    both = stack([a, b])
    assert isinstance(both, IDMPolicy) and torch.equal(both.params, torch.cat([a.params, b.params]))
    assert stack([a]) is None and stack([a, object()]) is None
    assert stack([IDMPolicy(a.params, 0.2, 9.0), b]) is None  # other settings: one by one


def test_a_kind_name_taken_by_another_module_is_an_error():
    other = dataclasses.replace(KINDS["zero"], fit=lambda task: {})
    with pytest.raises(ValueError, match="registered twice"):
        register(other)
    assert KINDS["zero"].fit is not other.fit
