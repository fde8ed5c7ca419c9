# Entry point config of `python -m carfollow.reproduce` (make reproduce / reproduce-quick).
# Schemas: carfollow/config.py (ReproduceConfig). Profiles: conf/experiment/*.yaml.
defaults:
  - reproduce_schema
  - data: synthetic
  - experiment: full
  - _self_

# Everything the pipeline writes (data, calibration jobs, TensorBoard logs, figures, report)
# goes below this one folder: paths.root=DIR moves all of it (Hydra's run folder follows it).
paths:
  root: reports/${name}${data.report_suffix}

hydra:
  run:
    dir: ${paths.root}
  job:
    chdir: false
