# NGSIM I-80 leader/follower pairs (feet on disk, SI inside). One period per follower, so the
# pairs are pooled into one "driver": calibration = the manifest's train pairs, validation = test.
defaults:
  - schema
name: ngsim_i80
path: ../shared/data/ngsim_i80
format: ngsim_i80
pooled: true
report_suffix: -ngsim_i80
# A pair is ~65 s (median), about three times a paper-like period (the synthetic drivers': ~25 s),
# so an episode of 25 pairs holds about the steps of the paper's 70 periods (docs/deviations.md 30).
episode_periods: 25
