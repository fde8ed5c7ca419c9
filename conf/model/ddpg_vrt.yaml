# DDPGvRT: speed reward, 1 s reaction time (last 10 states). Table 2 hyperparameters are the schema defaults
# (carfollow/models/ddpg/config.py); choices the paper leaves open: docs/deviations.md.
defaults:
  - ddpg_schema

kind: ddpg
name: ddpg_vrt
reward: speed
history: 10
hidden: 100
# an episode's periods for a driver holding more: the data's recommendation (data.episode_periods)
periods_per_episode: ${data.episode_periods}
