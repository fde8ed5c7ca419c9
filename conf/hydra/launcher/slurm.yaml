# A SLURM CPU cluster (submitit). Adjust partition/account to your site:
#   python -m carfollow.train -m hydra/launcher=slurm hydra.launcher.partition=cpu ...
defaults:
  - submitit_slurm
timeout_min: 240
# one core per torch thread of the job (`threads=`, which the pipeline passes on to every job)
cpus_per_task: ${threads}
mem_gb: 4
tasks_per_node: 1
nodes: 1
array_parallelism: 64
partition: null
setup:
  - export OMP_NUM_THREADS=${threads}
