# DDPGv: speed reward, current state only. Table 2 hyperparameters are the schema defaults
# (carfollow/models/ddpg/config.py); choices the paper leaves open: docs/deviations.md.
defaults:
  - ddpg_schema

kind: ddpg
name: ddpg_v
reward: speed
history: 1
hidden: 30
# an episode's periods for a driver holding more: the data's recommendation (data.episode_periods)
periods_per_episode: ${data.episode_periods}
