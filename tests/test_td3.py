"""TD3 (algorithm: td3, model td3_vrt): its hand-written update is the textbook one computed by
autograd and torch.optim.Adam, masked agents do not move, batching and idle-agent subsets change
nothing, a run resumes bit for bit, and the entry point trains it on a small custom file. Tiny
configs: the whole file runs in seconds."""

from __future__ import annotations

import pytest
import torch

from carfollow.data.dataset import Dataset
from carfollow.models import load_checkpoint, load_policy
from carfollow.models.ddpg import KIND, DDPGConfig
from carfollow.models.ddpg.agent import _leaves
from carfollow.models.ddpg.buffer import Columns
from carfollow.models.ddpg.config import check_config
from carfollow.models.ddpg.networks import init_twin_table, mlp_views, network_shapes
from carfollow.models.ddpg.streams import BlockStream, normal_draw
from carfollow.models.ddpg.td3 import TD3Learner
from carfollow.models.ddpg.trainer import BatchTrainer, config_changes, config_dict

from .helpers import ddpg_trainer, make_periods, run_until_killed, transition_rows

TD3 = {"algorithm": "td3", "history": 3}


@pytest.fixture(scope="module")
def data() -> Dataset:
    # drivers with different period counts and lengths: lockstep must mask agents that finish early
    return Dataset(make_periods("a", 4, 2, 40, 1) + make_periods("b", 3, 2, 30, 2) + make_periods("c", 5, 2, 35, 3))


def strip_timing(history):
    return [[{k: v for k, v in e.items() if k != "seconds"} for e in h] for h in history]


# --- the update against autograd ----------------------------------------------------------------
GAMMA, TAU, LR_A, LR_C, SIGMA, CLIP, BLOCK = 0.9, 0.05, 1e-2, 2e-2, 0.2, 0.5, 8


def _learner(K, N, history=3, hidden=6, extra=True):
    layout = network_shapes(history, hidden, extra, twin_critics=True)
    cols = Columns(3 * history, layout.critic.n_in - layout.actor.n_in - 1)
    params = init_twin_table(layout, [torch.Generator().manual_seed(k) for k in range(K)],
                             [torch.Generator().manual_seed(100 + k) for k in range(K)], final_init=0.3)
    smoothing = BlockStream([torch.Generator().manual_seed(200 + k) for k in range(K)], BLOCK, normal_draw(N))
    learner = TD3Learner(layout, cols, params, GAMMA, TAU, LR_A, LR_C, policy_noise=SIGMA, noise_clip=CLIP,
                         policy_delay=2, smoothing=smoothing)
    return learner, cols


class Reference:
    """One agent's TD3 in plain autograd: separate leaf tensors, torch.optim.Adam, its own normals."""

    def __init__(self, learner: TD3Learner, k: int, N: int):
        L = learner.layout
        row = learner.params[k].clone()
        self.shapes = (L.actor, L.critic, L.critic)
        self.online = [torch.nn.Parameter(row[c].clone()) for c in (L.actor_cols, L.critic1_cols, L.critic2_cols)]
        self.targets = [p.detach().clone() for p in self.online]
        self.actor_opt = torch.optim.Adam(self.online[:1], lr=LR_A)
        self.critic_opt = torch.optim.Adam(self.online[1:], lr=LR_C)
        # the agent's stream: blocks of BLOCK x N normals from its generator, one row per update
        g = torch.Generator().manual_seed(200 + k)
        self.normals = torch.cat([torch.randn(BLOCK, N, generator=g) for _ in range(4)])
        self.updates = 0
        self.critic1_losses = []

    def net(self, i, flat, x):
        p = mlp_views(flat.unsqueeze(0), self.shapes[i])
        return (torch.relu(x[..., 1:] @ p.W1[0] + p.b1[0]) @ p.W2[0] + p.b2[0])[..., 0]

    def update(self, rows, cols, w):
        ta, tc1, tc2 = self.targets
        with torch.no_grad():
            noise = (SIGMA * self.normals[self.updates]).clamp(-CLIP, CLIP)
            a2 = (torch.tanh(self.net(0, ta, rows[:, cols.next_actor_input])) + noise).clamp(-1, 1)
            x2 = torch.cat([rows[:, cols.next_critic_state], a2[:, None]], dim=1)
            q2 = torch.minimum(self.net(1, tc1, x2), self.net(2, tc2, x2))
            y = rows[:, cols.reward] + GAMMA * (1 - rows[:, cols.terminated]) * q2
        x = rows[:, cols.critic_input]
        q1 = self.net(1, self.online[1], x)
        loss1 = (w * (q1 - y) ** 2).mean()
        self.critic1_losses.append(float(loss1.detach()))  # what the learner logs: importance-weighted, as minimised
        loss = loss1 + (w * (self.net(2, self.online[2], x) - y) ** 2).mean()
        self.critic_opt.zero_grad()
        loss.backward()
        self.critic_opt.step()
        self.updates += 1
        if self.updates % 2 == 0:
            a = torch.tanh(self.net(0, self.online[0], rows[:, cols.actor_input]))
            q_pi = self.net(1, self.online[1], torch.cat([rows[:, cols.critic_state], a[:, None]], dim=1))
            self.actor_opt.zero_grad()
            (-q_pi.mean()).backward()
            self.actor_opt.step()
            for t, p in zip(self.targets, self.online):
                t.lerp_(p.detach(), TAU)
        return (q1 - y).abs().detach()


def test_td3_update_matches_autograd_and_masked_agents_do_not_move():
    K, N = 3, 16
    learner, cols = _learner(K, N)
    refs = [Reference(learner, k, N) for k in range(K)]
    L = learner.layout
    # agent 2 sits out updates 1 and 4: its delayed steps fall on other updates than the others'
    masks = [[True, True, True], [True, True, False], [True, True, True], [True, True, True],
             [True, True, False], [True, True, True], [True, True, True]]
    for u, m in enumerate(masks):
        mask = torch.tensor(m)
        batch = transition_rows(cols, K, N, seed=u)
        weights = None if u % 2 else torch.rand(K, N, generator=torch.Generator().manual_seed(50 + u)) + 0.5
        before = [t.clone() for t in _leaves(learner.tables())] + [learner.smoothing.ptr.clone()]
        actor_before = learner.params[:, L.actor_cols].clone()
        td = learner.update(batch, mask, weights, return_td=True)
        for k in range(K):
            if not m[k]:  # nothing of a masked agent moves: tables, clocks, moments, its stream
                after = _leaves(learner.tables()) + [learner.smoothing.ptr]
                assert all(torch.equal(a[k], b[k]) for a, b in zip(before, after, strict=True)), (u, k)
                continue
            w = torch.ones(N) if weights is None else weights[k]
            td_ref = refs[k].update(batch[k], cols, w)
            torch.testing.assert_close(td[k], td_ref, atol=1e-5, rtol=1e-4)
            delayed = refs[k].updates % 2 == 0
            assert int(learner.actor_clock.steps[k]) == refs[k].updates // 2
            if not delayed:  # a critics-only step leaves the actor and every target alone
                assert torch.equal(learner.params[k, L.actor_cols], actor_before[k])
                assert torch.equal(learner.targets[k], before[1][k])
            for c, p, t in zip((L.actor_cols, L.critic1_cols, L.critic2_cols), refs[k].online, refs[k].targets):
                torch.testing.assert_close(learner.params[k, c], p.detach(), atol=2e-5, rtol=1e-4)
                torch.testing.assert_close(learner.targets[k, c], t, atol=2e-5, rtol=1e-4)
    assert [r.updates for r in refs] == [7, 7, 5] and learner.clock.steps.tolist() == [7, 7, 5]
    assert learner.actor_clock.steps.tolist() == [3, 3, 2]
    stats = learner.take_stats()
    assert stats["updates"].tolist() == [7, 7, 5] and stats["actor_updates"].tolist() == [3, 3, 2]
    # the logged critic loss is the one minimised, importance weights included (prioritized replay)
    torch.testing.assert_close(stats["critic_loss"], torch.tensor([sum(r.critic1_losses) / len(r.critic1_losses)
                                                                   for r in refs]), atol=1e-5, rtol=1e-4)


def test_targets_use_the_smaller_critic_and_clipped_smoothing():
    learner, cols = _learner(2, 64)
    rows = transition_rows(cols, 2, 64, seed=0).transpose(1, 2).contiguous()
    huge = torch.full((2, 64), 100.0)  # clipped to noise_clip: a' = clip(mu'(s') + 0.5, -1, 1)
    y = learner.td_target(rows, huge)[:, 0]
    t = learner.target_nets
    ref = Reference(learner, 0, 64)
    a = (torch.tanh(ref.net(0, ref.targets[0], rows[0, cols.next_actor_input].T)) + CLIP).clamp(-1, 1)
    x = torch.cat([rows[0, cols.next_critic_state].T, a[:, None]], dim=1)
    q1, q2 = ref.net(1, ref.targets[1], x), ref.net(2, ref.targets[2], x)
    assert not torch.equal(q1, q2) and (q1 < q2).any() and (q2 < q1).any()
    r, term = rows[0, cols.reward], rows[0, cols.terminated]
    torch.testing.assert_close(y[0], r + GAMMA * (1 - term) * torch.minimum(q1, q2), atol=1e-5, rtol=1e-5)
    assert t.critic2 is not t.critic


# --- batching, subsets, resume ------------------------------------------------------------------
def test_td3_agents_trained_together_equal_agents_trained_alone(data, tmp_path):
    drivers = ["a", "b", "c"]
    together = ddpg_trainer(data, drivers, tmp_path / "all", **TD3)
    together.run(resume=False)
    L = together.learner
    assert all(h[-1]["updates"] > 0 for h in together.history), "tiny config must update"
    assert len({int(s) for s in together.steps}) == 3, "agents must differ in episode length"
    for k, d in enumerate(drivers):
        alone = ddpg_trainer(data, [d], tmp_path / d, **TD3)
        alone.run(resume=False)
        A = alone.learner
        for name in ("params", "targets"):
            torch.testing.assert_close(getattr(L, name)[k], getattr(A, name)[0], atol=1e-5, rtol=0)
        assert int(L.clock.steps[k]) == int(A.clock.steps[0]) > 0
        assert int(L.actor_clock.steps[k]) == int(A.actor_clock.steps[0]) == int(A.clock.steps[0]) // 2
        assert int(L.smoothing.ptr[k]) == int(A.smoothing.ptr[0])
        assert strip_timing([together.history[k]])[0][0]["updates"] == alone.history[0][0]["updates"]
        assert together.choices(k) == alone.choices(0)


def test_td3_updates_that_skip_idle_agents_change_nothing(data, tmp_path, monkeypatch):
    """Subset learners (idle agents skipped) draw their smoothing noise from the whole learner's
    stream: the run is bitwise the masked full update's."""
    drivers, overrides = ["a", "b", "c"], {**TD3, "replay_start": 100}
    subsets = []
    subset = TD3Learner.subset
    monkeypatch.setattr(TD3Learner, "subset", lambda self, agents: subsets.append(agents.tolist()) or subset(self, agents))
    compact = ddpg_trainer(data, drivers, tmp_path / "compact", **overrides)
    compact.run(resume=False)
    assert [0, 2] in subsets and len(subsets) >= 3, subsets
    monkeypatch.setattr(BatchTrainer, "_compact", lambda self, part, m: None)
    full = ddpg_trainer(data, drivers, tmp_path / "full", **overrides)
    full.run(resume=False)
    for a, b in zip(_leaves(compact.learner.tables()), _leaves(full.learner.tables()), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(compact.learner.smoothing.ptr, full.learner.smoothing.ptr)
    assert strip_timing(compact.history) == strip_timing(full.history)


def test_td3_resume_after_interruption_equals_uninterrupted_run(data, tmp_path):
    full = ddpg_trainer(data, ["a", "b"], tmp_path / "full", episodes=3, **TD3)
    full.run(resume=False)

    cut = ddpg_trainer(data, ["a", "b"], tmp_path / "cut", episodes=3, **TD3)
    run_until_killed(cut, 2)
    # the saved state loads as plain tensors and holds the TD3 learner's own tables
    saved = torch.load(tmp_path / "cut" / "state.pt", weights_only=True)["state"]["learner"]
    assert {"actor_clock", "smoothing"} <= set(saved)
    resumed = ddpg_trainer(data, ["a", "b"], tmp_path / "cut", episodes=3, **TD3)
    resumed.run(resume=True)
    assert resumed.episodes_done == 3
    for a, b in zip(_leaves(full.learner.tables()), _leaves(resumed.learner.tables()), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(full.learner.smoothing.ptr, resumed.learner.smoothing.ptr)
    assert strip_timing(full.history) == strip_timing(resumed.history)
    # a DDPG run cannot continue a TD3 state, nor the other way round
    with pytest.raises(ValueError, match="algorithm"):
        ddpg_trainer(data, ["a", "b"], tmp_path / "cut", episodes=4, history=3).run(resume=True)


# --- config and entry point ---------------------------------------------------------------------
def test_td3_config_is_checked_and_old_configs_keep_their_meaning():
    for bad, key in (({"algorithm": "sac"}, "algorithm"), ({**TD3, "policy_delay": 0}, "policy_delay"),
                     ({**TD3, "noise_clip": -1.0}, "noise_clip"), ({**TD3, "policy_noise": -0.1}, "policy_noise"),
                     ({"policy_delay": 3}, "policy_delay")):  # a TD3 key on a DDPG learner is not read
        with pytest.raises(ValueError, match=key):
            check_config(DDPGConfig(**bad))
    # a run saved before the TD3 keys existed is the same DDPG run; a TD3 one differs from it
    old = {k: v for k, v in config_dict(DDPGConfig(name="ddpg_vrt")).items()
           if k not in ("algorithm", "policy_noise", "noise_clip", "policy_delay")}
    assert config_changes(old, DDPGConfig(name="ddpg_vrt")) == []
    assert config_changes(old, DDPGConfig(name="ddpg_vrt", algorithm="td3")) == ["algorithm: 'ddpg' -> 'td3'"]
    assert KIND.labels["td3_vrt"] == "TD3vRT" and "td3_vrt" not in KIND.models


def test_td3_vrt_composes_and_trains_through_the_entry_point(data, tmp_path):
    from hydra import compose, initialize_config_dir

    from carfollow.train import CONF_DIR, run

    path = Dataset(data.select("a").periods).save(tmp_path / "a.csv")
    overrides = ["data=custom", f"data.path={path}", f"paths.root={tmp_path}/runs", "model.episodes=2",
                 "model.replay_start=30", "model.batch_size=8", "model.buffer_size=100", "progress=false"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="train", overrides=["model=td3_vrt", *overrides])
        vrt = compose(config_name="train", overrides=["model=ddpg_vrt", *overrides])
    # DDPGvRT's state, reward and sizes; only the learner differs
    mine, theirs = dict(cfg.model), dict(vrt.model)
    assert {k for k in mine if mine[k] != theirs[k]} == {"name", "algorithm"}
    assert cfg.model.name == "td3_vrt" and cfg.model.algorithm == "td3" and cfg.model.hidden == 100
    cfg.model.hidden = 4  # tiny networks for the run
    result = run(cfg, tmp_path / "job")
    assert result["drivers"]["a"]["validation"]["periods"] == 2
    payload = load_checkpoint(result["checkpoints"]["a"])
    assert payload["ddpg_config"]["algorithm"] == "td3"
    layout = network_shapes(10, 4, False, twin_critics=True)
    assert payload["critic"]["params"].shape == (1, 2 * layout.critic.numel)  # both critics kept
    assert payload["history"][-1]["updates"] > 0
    policy = load_policy(result["checkpoints"]["a"])
    assert policy.history == 10
    window = torch.tensor([[10.0, 0.5, 20.0]]).expand(10, 3)
    assert policy.acceleration(window.unsqueeze(0)).abs().item() <= 3.0
