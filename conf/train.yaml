# Entry point config of `python -m carfollow.train`. Schemas: carfollow/config.py.
defaults:
  - train_schema
  - data: synthetic
  - model: ddpg_v
  # a reproduce profile (conf/experiment/*.yaml): its data, per-kind overrides, seeds and progress
  - experiment: null
  - _self_

driver: all
seed: 0
threads: 1

# Outputs are set here, and only here: one stable folder per (data, model, driver, seed), so
# that a finished job is recognised and skipped, and an interrupted one resumes in place.
hydra:
  run:
    dir: ${paths.root}/${data.name}/${model.name}/${driver_folder:${driver},${drivers_per_job},${driver_block}}/${seed_folder:${seed},${seeds}}
  sweep:
    dir: ${paths.root}
    subdir: ${data.name}/${model.name}/${driver_folder:${driver},${drivers_per_job},${driver_block}}/${seed_folder:${seed},${seeds}}
  job:
    chdir: false
