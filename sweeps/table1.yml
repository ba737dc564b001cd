# The thesis's Table 1 protocol on the benchmark datasets (../shared/minari, see ../shared/BENCH.md):
# 8 datasets x {BC, CQL, RCQL} x 3 seeds, 1M gradient steps, evaluation every 5,000 steps with 10
# episodes (D4RL/CORL), hyperparameters from zoo_configs/; plus the two ablations on Hopper random and
# medium, as in benchmarks/run_quality.py. 84 runs. On a Ray cluster with a shared disk:
#
#   ray start --head --port 6379              # head node; on the others: ray start --address HEAD:6379
#   python -m rcql_sb3.sweep sweeps/table1.yml --ray-address auto --minari-path /shared/minari \
#       --results /shared/results/table1 -f /shared/logs/table1
#   python benchmarks/make_results.py --results /shared/results/table1 --out table1.md
#
# What it costs (docs/SWEEPS.md): about 70 CPU-core-hours per CQL/RCQL run at this protocol
# (~4,200 core-hours for the grid), so plan for a cluster or GPUs (device: cuda, gpus_per_run: 0.25).
# For the benchmark budget use `-n 20000 --n-evaluations 10` (about 1.5 core-hours per run).
datasets:
  - bench/hopper/random-v0
  - bench/hopper/medium-v0
  - bench/hopper/medium-expert-v0
  - bench/hopper/expert-v0
  - bench/halfcheetah/random-v0
  - bench/halfcheetah/medium-v0
  - bench/halfcheetah/medium-expert-v0
  - bench/halfcheetah/expert-v0
algos:
  bc: {}
  cql: {}
  rcql: {}
  rcql-relax-only:
    algo: rcql
    hyperparams: {optimality_weighting: false}
    datasets: [bench/hopper/random-v0, bench/hopper/medium-v0]
  rcql-weight-only:
    algo: rcql
    hyperparams: {relaxation: false}
    datasets: [bench/hopper/random-v0, bench/hopper/medium-v0]
seeds: [0, 1, 2]
n_timesteps: 1000000
eval_freq: 5000
eval_episodes: 10
device: cpu
cpus_per_run: 1
results: sweeps/results/table1
log_folder: logs/sweeps/table1
