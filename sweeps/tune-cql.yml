# The benchmark's tuning study of CQL (issue 14): the same budget, seeds, score and number of trials
# as sweeps/tune-rcql.yml (see there for the command; --study-name cql-hopper-medium, ...).
# Searched: eta (cql_alpha) and the warm start (init_from_behavior: the actor from a BC policy,
# like CQL's BC warm-up).
datasets: [bench/hopper/medium-v0, bench/hopper/random-v0]
algos: [cql]
seeds: [0, 1]
n_timesteps: 10000
n_evaluations: 10
eval_episodes: 10
hyperparams:
  precision: fp32  # as sweeps/tune-rcql.yml (see there)
  compile: true  # as sweeps/tune-rcql.yml (see there)
search_space:
  cql_alpha: {type: float, low: 0.5, high: 20.0, log: true}
  init_from_behavior: [false, true]
  actor_learning_rate: null
  learning_rate: null
