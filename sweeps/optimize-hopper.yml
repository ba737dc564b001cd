# Hyperparameter search for RCQL on the benchmark Hopper medium dataset (rl-zoo's -optimize):
#
#   python -m rcql_sb3.sweep sweeps/optimize-hopper.yml --optimize --n-trials 50 \
#       --storage sqlite:///logs/optimize/rcql-hopper.db --study-name rcql-hopper --n-jobs 4 \
#       --minari-path ../shared/minari
#
# Each trial is a 20,000-step run scored by the normalized return of its final evaluation; the median
# pruner stops trials that are below the median of earlier trials at the same step (after the first
# third). Parameters in `hyperparams` stay fixed; the others of SEARCH_SPACES["rcql"] (rcql_sb3/cli/sweep.py)
# are sampled, `search_space` narrows or widens them. The best trial is printed as a zoo_configs block.
datasets: [bench/hopper/medium-v0]
algos: [rcql]
n_timesteps: 20000
n_evaluations: 10
eval_episodes: 10
hyperparams:
  behavior_pretrain_steps: 2000
search_space:
  cql_alpha: {type: float, low: 1.0, high: 10.0, log: true}
  relax_log_c: [null, 0.0, 2.0]
