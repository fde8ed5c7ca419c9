# NGSIM events in the TransFollower T x 4 format; no driver ids, so pooled:
# calibration = val_NGSIM.npy, validation = test_NGSIM.npy.
defaults:
  - schema
name: ngsim_transfollower
path: ../shared/data/ngsim_transfollower
format: transfollower
pooled: true
report_suffix: -ngsim_transfollower
# The shared files are object arrays of events (pickled): read by an explicit opt-in, for these
# files only (a user's own .npy stays refused unless data.allow_pickle=true; docs/data.md).
allow_pickle: true
