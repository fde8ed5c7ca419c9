# @package _global_
# A miniature of the pipeline for tests: every stage, in about a minute. Not for conclusions.
name: tiny
profile: tiny  # this file: the calibration jobs compose experiment=tiny too
description: "Tiny test profile: 4 drivers x 10 periods, 2 DDPG episodes, a token GA; checks plumbing only."
launcher: basic
progress: false
seeds: [0, 1]
data:
  synth:
    drivers: 4
    periods: 10
    calibration: 7
overrides:
  ddpg: {episodes: 2, replay_start: 200, batch_size: 32, buffer_size: 2000}
  idm: {population: 8, max_generations: 3, stall_generations: 2, runs: 1}
  nna: {epochs: 3}
  rnn: {epochs: 2}
adaptivity:
  n_drivers: 1
  episodes: 2
