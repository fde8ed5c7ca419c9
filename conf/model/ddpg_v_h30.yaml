# DDPGv-H30: DDPGvRT with a 3 s reaction window (the last 30 states, 90 inputs) instead of the
# paper's 1 s: the synthetic drivers' reaction delays reach 1.5 s. Everything else is DDPGvRT's
# (speed reward, 100 hidden units, Table 2); docs/deviations.md "3 s reaction windows".
defaults:
  - ddpg_schema

kind: ddpg
name: ddpg_v_h30
reward: speed
history: 30
hidden: 100
# an episode's periods for a driver holding more: the data's recommendation (data.episode_periods)
periods_per_episode: ${data.episode_periods}
