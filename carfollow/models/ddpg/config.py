"""The DDPG car-following agent's settings: Table 2 of the paper as defaults, plus every choice
the paper leaves open (each listed, with its default, in docs/deviations.md)."""

from __future__ import annotations

from dataclasses import dataclass

REWARDS = ("speed", "spacing")
SELECTIONS = ("honest", "paper", "calibration", "last")
PERIOD_ORDERS = ("data", "shuffle")
WARMUP_POLICIES = ("uniform", "ou")
ALGORITHMS = ("ddpg", "td3")
#: TD3's own settings (Fujimoto et al. 2018), which a ``ddpg`` learner does not read.
TD3_KEYS = ("policy_noise", "noise_clip", "policy_delay")
REPLAYS = ("uniform", "prioritized")


def unread_keys(cfg) -> tuple[str, ...]:
    """The settings a model config does not read (:attr:`~carfollow.models.registry.ModelKind.unread`):
    TD3's, unless it is a TD3 learner."""
    return () if cfg.algorithm == "td3" else TD3_KEYS


@dataclass
class DDPGConfig:
    kind: str = "ddpg"
    """Model kind (fixed)."""
    name: str = "ddpg_v"
    """Label used in reports and output folders (ddpg_s, ddpg_v, ddpg_vrt, ddpg_srt, td3_vrt)."""

    # --- what the agent imitates and sees -------------------------------------------------------
    reward: str = "speed"
    """Disparity the reward measures: ``speed`` (DDPGv, Eq. 8) or ``spacing`` (DDPGs, Eq. 7)."""
    history: int = 1
    """States the actor and critic read: 1 (current state) or 10 (1 s reaction time, RT variants)."""
    hidden: int = 30
    """Hidden ReLU units of actor and critic (30; 100 for the RT variants)."""
    critic_action_history: bool = False
    """RT reading of '30 or 40 inputs': also feed the critic the last ``history`` actions (40 inputs)
    instead of the current one only (31). Default off (docs/deviations.md)."""
    max_acc: float = 3.0
    """Acceleration bound, m/s^2: the actor's tanh output is multiplied by it."""
    final_init: float = 3e-3
    """Output layers of actor and critic start in U(-final_init, final_init) (Lillicrap et al. 2016);
    hidden layers use the torch.nn.Linear default."""

    # --- learner --------------------------------------------------------------------------------
    algorithm: str = "ddpg"
    """Learner: ``ddpg`` (the paper's, Algorithm 1) or ``td3`` (Fujimoto et al. 2018: twin critics,
    target policy smoothing, actor and targets updated every ``policy_delay``-th update;
    :mod:`.td3`, docs/deviations.md). Everything else (state, reward, exploration, protocol) is
    the same for both."""
    policy_noise: float = 0.2
    """TD3 only: standard deviation of the Gaussian noise added to the target actor's action in
    the critic's target, on the actor's [-1, 1] output (Fujimoto et al. 2018: 0.2)."""
    noise_clip: float = 0.5
    """TD3 only: that noise is clipped to [-noise_clip, noise_clip] before it is added (and the
    noisy action to [-1, 1]), on the actor's [-1, 1] output (Fujimoto et al. 2018: 0.5)."""
    policy_delay: int = 2
    """TD3 only: the actor and all target networks are updated on every ``policy_delay``-th update
    of an agent's critics (Fujimoto et al. 2018: 2); 1 updates them every time."""

    # --- reward ---------------------------------------------------------------------------------
    reward_eps: float = 1e-2
    """eps in r = -log(|x_sim - x_obs| / max(x_obs, floor) + eps): caps the reward of a perfect step
    at -log(eps) (NOTES item 1)."""
    reward_floor: float = 1.0
    """floor in the reward's denominator, in the reward quantity's unit (m/s or m): keeps stopped
    traffic (x_obs = 0) finite (NOTES item 7)."""
    collision_penalty: float = -10.0
    """Added to the reward of a transition whose spacing reaches <= 0; that transition terminates
    the period (no bootstrap)."""

    # --- Table 2 --------------------------------------------------------------------------------
    actor_lr: float = 5e-4
    """Adam learning rate of the actor (Table 2)."""
    critic_lr: float = 5e-4
    """Adam learning rate of the critic (Table 2)."""
    adam_beta1: float = 0.9
    """Adam first-moment decay (Kingma & Ba default; the paper is silent)."""
    adam_beta2: float = 0.999
    """Adam second-moment decay (Kingma & Ba default)."""
    adam_eps: float = 1e-8
    """Adam denominator epsilon (Kingma & Ba default)."""
    critic_weight_decay: float = 0.0
    """L2 penalty on the critic's weights, added to its gradient as in ``torch.optim.Adam``
    (Lillicrap et al. used 1e-2; the paper does not mention one)."""
    gamma: float = 0.9
    """Discount factor (Table 2)."""
    batch_size: int = 256
    """Minibatch size per update (Table 2)."""
    replay_start: int = 7000
    """Environment steps of the random policy, without updates, before learning starts (Table 2);
    counted per agent over the whole run."""
    buffer_size: int = 10000
    """Replay memory capacity per agent (Table 2); the oldest transitions are overwritten."""
    tau: float = 0.01
    """Soft target update rate (Table 2)."""
    updates_per_step: int = 1
    """Gradient updates per environment step after replay start (Algorithm 1: 1)."""

    # --- replay memory (the paper's future work: prioritized replay) -----------------------------
    replay: str = "uniform"
    """How minibatches are drawn from the memory: ``uniform`` (the paper, Algorithm 1) or
    ``prioritized`` (proportional prioritized replay, Schaul et al. 2016: in proportion to
    ``(|TD error| + per_eps)^per_alpha``, the critic's loss weighted by importance-sampling weights;
    :mod:`carfollow.models.ddpg.prioritized`, docs/deviations.md). The ``per_*`` keys matter only
    for ``prioritized``."""
    per_alpha: float = 0.6
    """Prioritization exponent alpha (0: uniform; Schaul et al.'s proportional Atari value 0.6)."""
    per_beta0: float = 0.4
    """Importance-sampling exponent at an agent's first update (Schaul et al.: 0.4), raised linearly
    to 1 over its planned updates: ``updates_per_step x (episodes x steps of one episode -
    replay_start)``, the steps of an episode being those of the agent's training periods (their
    expected number for a pooled driver that draws ``periods_per_episode``); collisions end periods
    early, so beta may stop a little short of 1."""
    per_eps: float = 1e-6
    """Added to |TD error| before the exponent, so that no transition's priority is 0."""

    # --- exploration ----------------------------------------------------------------------------
    ou_theta: float = 0.15
    """Ornstein-Uhlenbeck mean reversion (Section 4.5)."""
    ou_sigma: float = 0.2
    """Ornstein-Uhlenbeck scale (Section 4.5), on the actor's [-1, 1] output (NOTES item 6)."""
    ou_dt: float = 1.0
    """Ornstein-Uhlenbeck time step (Lillicrap et al.: 1 per environment step)."""
    warmup_policy: str = "uniform"
    """Random policy of the replay-start phase: ``uniform`` (a ~ U(-max_acc, max_acc)) or ``ou``
    (the OU noise alone, temporally correlated)."""

    # --- protocol (Section 5.4) ------------------------------------------------------------------
    episodes: int = 60
    """Training episodes; one episode = the driver's training periods simulated in sequence."""
    period_order: str = "data"
    """Order of the periods within an episode: ``data`` (the dataset's order, every episode) or
    ``shuffle`` (a new permutation per episode from the agent's own generator)."""
    selection: str = "honest"
    """Episode whose actor is kept: ``honest`` (smallest spacing RMSPE on the run's selection slice
    of the calibration periods, which is not trained on: ``selection_holdout`` of the job, the
    slice every kind selects on), ``paper`` (smallest training + validation spacing RMSPE, as
    printed; looks at the validation periods), ``calibration`` (smallest spacing RMSPE on the
    training periods themselves: in-sample, no held-out data) or ``last``. Every rule's choice is
    tracked in the same run whichever is kept."""
    periods_per_episode: int = 70
    """Training periods per episode for a driver holding more than this many (pooled data: one
    driver for every NGSIM pair): each episode is a fresh draw of this many of the driver's
    training periods, without replacement within the episode, from the agent's own ``episode``
    generator (then laid out in data order, or shuffled by ``period_order``), so that an episode
    costs about what a paper driver's costs (70 calibration periods) whatever the pool size. A
    driver with at most this many training periods (every synthetic driver: 70, or 60 with
    ``selection: honest``) trains on all of them every episode and draws nothing, bit for bit as
    before the key existed. 0: always every training period (docs/deviations.md)."""

    # --- execution ------------------------------------------------------------------------------
    max_agents_per_batch: int = 60
    """Agents (drivers x seeds) trained together in lockstep as one batched trainer (speed only;
    results do not change). 60 holds the paper's 20 drivers x 3 seeds in one trainer, the cheapest
    packing measured (experiments/bench_lockstep.py --packings: 2.82x one seed at the reaction-time
    shapes against 3.00x for three trainers of 20; 1.44x against 3.00x at DDPGs/DDPGv's)."""
    flush_denormals: bool = True
    """Treat subnormal floats (below 1.2e-38) as zero while training (``torch.set_flush_denormal``):
    once an actor saturates, its Adam moments decay into the subnormal range, where x86 arithmetic
    is 10-100x slower (after 18 DDPGvRT episodes a quarter of the actor's first moments were
    subnormal, and an Adam step on them took 3x as long). The flushed values are some 30 orders of
    magnitude below the weights; runs stay deterministic per seed. False: IEEE subnormals."""
    noise_block: int = 512
    """Random numbers drawn per agent at a time (exploration and minibatch indices); part of the
    random stream's definition, so changing it changes results."""


def check_config(cfg: DDPGConfig) -> DDPGConfig:
    """Reject settings the trainer cannot honour, naming the key and the allowed values."""
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ValueError(f"ddpg config ({cfg.name}): {msg}")

    need(cfg.reward in REWARDS, f"reward={cfg.reward!r}; expected one of {REWARDS}")
    need(cfg.selection in SELECTIONS, f"selection={cfg.selection!r}; expected one of {SELECTIONS}")
    need(cfg.period_order in PERIOD_ORDERS, f"period_order={cfg.period_order!r}; expected one of {PERIOD_ORDERS}")
    need(cfg.warmup_policy in WARMUP_POLICIES,
         f"warmup_policy={cfg.warmup_policy!r}; expected one of {WARMUP_POLICIES}")
    need(cfg.algorithm in ALGORITHMS, f"algorithm={cfg.algorithm!r}; expected one of {ALGORITHMS}")
    need(cfg.policy_noise >= 0, f"policy_noise={cfg.policy_noise} must be >= 0")
    need(cfg.noise_clip >= 0, f"noise_clip={cfg.noise_clip} must be >= 0")
    need(cfg.policy_delay >= 1, f"policy_delay={cfg.policy_delay} must be >= 1")
    if cfg.algorithm != "td3":  # a TD3 setting on a DDPG learner would be silently ignored
        unread = [k for k in TD3_KEYS if getattr(cfg, k) != getattr(DDPGConfig, k)]
        need(not unread, f"{', '.join(unread)} set, but only algorithm='td3' reads "
                         f"{'it' if len(unread) == 1 else 'them'} (algorithm={cfg.algorithm!r})")
    need(cfg.history >= 1, f"history={cfg.history} must be >= 1")
    need(cfg.hidden >= 1, f"hidden={cfg.hidden} must be >= 1")
    need(cfg.max_acc > 0, f"max_acc={cfg.max_acc} must be > 0")
    need(cfg.batch_size >= 1, f"batch_size={cfg.batch_size} must be >= 1")
    need(cfg.buffer_size >= 1, f"buffer_size={cfg.buffer_size} must be >= 1")
    need(cfg.batch_size <= cfg.buffer_size,
         f"batch_size={cfg.batch_size} must be <= buffer_size={cfg.buffer_size} (a minibatch is drawn from the "
         "replay memory)")
    need(cfg.replay_start >= 0, f"replay_start={cfg.replay_start} must be >= 0")
    need(cfg.updates_per_step >= 0, f"updates_per_step={cfg.updates_per_step} must be >= 0")
    need(cfg.episodes >= 1, f"episodes={cfg.episodes} must be >= 1")
    need(0.0 <= cfg.gamma <= 1.0, f"gamma={cfg.gamma} must be in [0, 1]")
    need(0.0 < cfg.tau <= 1.0, f"tau={cfg.tau} must be in (0, 1]")
    need(cfg.reward_eps > 0 and cfg.reward_floor > 0,
         f"reward_eps={cfg.reward_eps} and reward_floor={cfg.reward_floor} must be > 0 (the reward is a log)")
    need(cfg.critic_weight_decay >= 0, f"critic_weight_decay={cfg.critic_weight_decay} must be >= 0")
    need(cfg.periods_per_episode >= 0, f"periods_per_episode={cfg.periods_per_episode} must be >= 0 (0: all)")
    need(cfg.max_agents_per_batch >= 1, f"max_agents_per_batch={cfg.max_agents_per_batch} must be >= 1")
    need(cfg.replay in REPLAYS, f"replay={cfg.replay!r}; expected one of {REPLAYS}")
    need(cfg.per_alpha >= 0, f"per_alpha={cfg.per_alpha} must be >= 0 (0: uniform)")
    need(0.0 <= cfg.per_beta0 <= 1.0, f"per_beta0={cfg.per_beta0} must be in [0, 1]")
    need(cfg.per_eps > 0, f"per_eps={cfg.per_eps} must be > 0 (a priority of 0 is never drawn again)")
    need(cfg.noise_block >= 1, f"noise_block={cfg.noise_block} must be >= 1")
    return cfg
