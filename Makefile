# carfollow: `make help` lists the targets.
SHELL := /bin/bash
PY ?= .venv/bin/python
export OMP_NUM_THREADS ?= 1
DATA ?= synthetic
ARGS ?=
# SEEDS=3 -> seeds=[0,1,2]; unset: the profile's own seeds (full: the paper's one), except the
# NGSIM data, whose real-data protocol trains 3 seeds (docs/results-ngsim.md)
SEEDS ?= $(if $(filter ngsim_%,$(DATA)),3,)
SEED_ARG = $(if $(SEEDS),seeds=[$(shell seq -s, 0 $$(($(SEEDS) - 1)))])
LOGDIR ?= reports

.DEFAULT_GOAL := help

help: ## List the targets
	@grep -E '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  \033[36m%-18s\033[0m %s\n", $$1, $$2}'

setup: ## Create .venv and install torch (CPU) then the package with its dev extras
	python3 -m venv .venv
	$(PY) -m pip install torch==2.13.0
	$(PY) -m pip install -e ".[dev]"

setup-bench: setup ## Also install the benchmark extras (Stable-Baselines3, gymnasium)
	$(PY) -m pip install -e ".[dev,bench]"

# `make setup` first only when there is no .venv yet (CI runs `make setup` just before this).
setup-sumo: $(if $(wildcard $(PY)),,setup) ## Also install the SUMO extra (eclipse-sumo, libsumo; ~250 MB download)
	$(PY) -m pip install -e ".[dev,sumo]"

test: ## Run the test suite
	$(PY) -m pytest -q

data: ## Generate the default synthetic drivers into runs/data/
	$(PY) -m data_synth --out runs/data/synthetic-d20-p100-s0 --seed 0

describe: ## Table 1, styles and Figure 3 of a dataset (DATA=path, default the synthetic drivers)
	$(PY) -m carfollow.describe $(if $(filter synthetic,$(DATA)),runs/data/synthetic-d20-p100-s0,$(DATA)) --figure runs/figure3.png --force

reproduce: ## The whole paper at full scale (20 drivers, 100 periods, 60 episodes); SEEDS=3 for seeds 0-2; DATA=ngsim_i80 or ngsim_transfollower: NGSIM, 3 seeds
	$(PY) -m carfollow.reproduce experiment=full data=$(DATA) $(SEED_ARG) $(ARGS)

reproduce-learners: ## Issue 27: TD3vRT, DDPGvRT-PER and the 3 s windows against IDM, DDPGvRT, RNN (12 drivers, 3 seeds, paper settings; hours; DATA=ngsim_i80 etc.)
	$(PY) -m carfollow.reproduce experiment=learners data=$(DATA) $(ARGS)

reproduce-quick: ## Every stage of the paper, small (3 seeds; 5-13 min on 2 cores by the host, docs/performance.md)
	$(PY) -m carfollow.reproduce experiment=quick data=$(DATA) $(SEED_ARG) $(ARGS)

traffic: ## Learned drivers in traffic (string stability, ring waves, traffic mix, platoons) on REPORT's models (default reports/quick)
	$(PY) -m carfollow.traffic report=$(or $(REPORT),reports/quick) $(ARGS)

tensorboard: ## TensorBoard of every reproduce run (LOGDIR=runs for jobs started by hand)
	$(PY) -m tensorboard.main --logdir $(LOGDIR)

bench-ddpg: ## DDPG trainer throughput vs Stable-Baselines3 (needs `make setup-bench`)
	$(PY) experiments/bench_ddpg.py

bench-ddpg-rt: ## Reaction-time DDPG update speed, glibc's allocator defaults vs the pipeline's
	$(PY) experiments/bench_ddpg_rt.py

bench-update: ## One DDPG update, this tree vs BASE (default main): `make bench-update BASE=HEAD~1`
	$(PY) experiments/bench_update.py --baseline $(or $(BASE),main)

bench-lockstep: ## 3 seeds x 20 drivers packed as trainers of 20, 30, 60 against 1 seed (the default packing's figure)
	$(PY) experiments/bench_lockstep.py --packings

makespan: ## Wall time of the paper's 3 seeds on 2-256 cores from measured job costs (REPORT=dir for a run's own)
	$(PY) -m carfollow.makespan $(if $(REPORT),$(REPORT),--jobs experiments/full_run3_jobs.csv) --seeds 3 --drivers-per-job $(or $(PER_JOB),1) $(ARGS)

bench-learners: ## CPU cost per agent-step of TD3vRT, DDPGvRT-PER, DDPGv-H30 against DDPGvRT (issue 27's learners)
	$(PY) experiments/bench_learners.py

bench-idm: ## Time of one driver's full IDM GA calibration (12 runs)
	$(PY) experiments/bench_idm.py

bench-traffic: ## Closed-loop ring throughput (100 rings x 22 vehicles x 10 min), IDM and DDPGvRT, vs SUMO when installed
	$(PY) experiments/bench_traffic.py

bench: bench-ddpg bench-ddpg-rt bench-update bench-lockstep bench-learners bench-idm bench-traffic ## All benchmarks

slurm-up: ## Start a one-node SLURM cluster here (root, Debian 12; installs slurm-wlm, munge, MariaDB)
	tools/slurm-cluster.sh start

slurm-down: ## Stop the one-node SLURM cluster of `make slurm-up`
	tools/slurm-cluster.sh stop

sumo-agreement: ## SUMO vs the package's simulator: largest trajectory differences (needs make setup-sumo)
	$(PY) experiments/sumo_agreement.py

lint: ## ruff
	$(PY) -m ruff check carfollow data_synth experiments tests

clean: ## Remove caches (never runs/ or your data)
	rm -rf .pytest_cache .ruff_cache build dist *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

.PHONY: help setup setup-bench setup-sumo test data describe reproduce reproduce-quick tensorboard bench-ddpg bench-ddpg-rt bench-update bench-idm bench-traffic bench traffic slurm-up slurm-down sumo-agreement lint clean
