# @package _global_
# Every stage of the paper, small, with 3 seeds: under 15 minutes on 2 cores (measured in
# docs/performance.md). What is smaller than the paper is printed at the top of the report (description).
name: quick
profile: quick  # this file: the calibration jobs compose experiment=quick too
description: >-
  Quick profile: 6 synthetic drivers x 24 periods (17 calibration / 7 validation) instead of 20 x 100;
  DDPG 5 episodes with replay start 2000 (paper: 60 and 7000); IDM GA population 60, at most 40
  generations, 15 stall generations, 2 runs (paper: 300, 300, 100, 12); NNa 100 epochs; RNN 15 epochs;
  adaptivity 2 drivers (paper: 3), each retrained 3 episodes (full profile: 30); 3 seeds (paper: 1).
  Loess and every other setting as in the paper.
seeds: [0, 1, 2]
data:
  synth:
    drivers: 6
    periods: 24
    calibration: 17
overrides:
  ddpg: {episodes: 5, replay_start: 2000}
  idm: {population: 60, max_generations: 40, stall_generations: 15, runs: 2}
  nna: {epochs: 100}
  rnn: {epochs: 15}
adaptivity:
  n_drivers: 2
  episodes: 3
