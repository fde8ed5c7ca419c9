# @package _global_
# Every stage of the paper, small (3 seeds: about 21 minutes on 2 cores, docs/performance.md). What is smaller than the
# paper is printed at the top of the report (description).
name: quick
description: >-
  Quick profile: 6 synthetic drivers x 30 periods (21 calibration / 9 validation) instead of 20 x 100;
  DDPG 12 episodes with replay start 2000 (paper: 60 and 7000); IDM GA population 60, at most 40
  generations, 15 stall generations, 3 runs (paper: 300, 300, 100, 12); NNa 100 epochs; RNN 15 epochs;
  adaptivity 6 episodes; 3 seeds (paper: 1). Loess and every other setting as in the paper.
seeds: [0, 1, 2]
data:
  synth:
    drivers: 6
    periods: 30
    calibration: 21
overrides:
  ddpg: {episodes: 12, replay_start: 2000}
  idm: {population: 60, max_generations: 40, stall_generations: 15, runs: 3}
  nna: {epochs: 100}
  rnn: {epochs: 15}
adaptivity:
  episodes: 6
