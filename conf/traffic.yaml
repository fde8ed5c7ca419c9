# Entry point config of `python -m carfollow.traffic` (make traffic). Schema: carfollow/config.py
# (TrafficConfig). The job writes TRAFFIC.md, traffic.json and figures/traffic_*.png into the
# report folder, beside the reproduce run's REPORT.md (its own Hydra files in .hydra-traffic/).
defaults:
  - traffic_schema
  - data: synthetic
  - _self_

report: reports/quick

# Generated inputs (the synthetic platoons) go below the output folder, as the reproduce run's do.
paths:
  root: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: ${report}
  output_subdir: .hydra-traffic
  job:
    name: traffic
    chdir: false
