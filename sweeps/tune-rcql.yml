# The benchmark's tuning study of RCQL (issue 14, benchmarks/FINDINGS.md "Tuning"): the same budget
# and number of trials as sweeps/tune-cql.yml. One study per dataset, 8 trials, each trial two
# 10,000-step runs (seeds 0 and 1) scored by the mean of their last three evaluations; the first
# trial runs the untuned defaults (--enqueue-defaults). benchmarks/run_tuning.py runs all four
# studies, resumably; one study by hand:
#
#   rcql-sweep sweeps/tune-rcql.yml --optimize --dataset bench/hopper/medium-v0 --pruner none \
#       --score last3 --max-trials 8 --enqueue-defaults --minari-path ../shared/minari \
#       --storage sqlite:///benchmarks/results/tuning/studies.db --study-name rcql-hopper-medium
#
# Searched (thesis symbols): C (relax_log_c: log rho, fixed values, or "auto", C as the
# relax_c_quantile quantile of pi_beta'(a|s) at the dataset's actions), alpha_r (relax_alpha),
# tau (weight_temperature) and Alg. 1 line 1's warm start (init_from_behavior). eta stays 5.
datasets: [bench/hopper/medium-v0, bench/hopper/random-v0]
algos: [rcql]
seeds: [0, 1]
n_timesteps: 10000
n_evaluations: 10
eval_episodes: 10
hyperparams:
  # fp32: on the Intel Xeon (AVX-512 without avx512_bf16) these studies ran on, bf16 autocast is
  # emulated and a step takes twice as long as in fp32 (FINDINGS section 7); quality is within noise
  # either way at 10k steps (section 4). The 100k grid uses the same precision.
  precision: fp32
  # the compiled step (issue 15): the same losses and updates (tests/test_compile.py), ×1.12 (RCQL) and
  # ×1.30 (CQL mode) the eager step's speed on Hopper at one thread (FINDINGS section 5). From trial 1
  # of each study on; the default trials' seed 0 (trial 0) ran eager. Each record's hyperparams say which.
  compile: true
search_space:
  relax_log_c: [null, 0.0, 2.0, 4.0, auto]
  relax_c_quantile: {type: float, low: 0.1, high: 0.9, when: {relax_log_c: auto}}
  relax_alpha: {type: float, low: 0.25, high: 4.0, log: true}
  weight_temperature: {type: float, low: 1.0, high: 100.0, log: true}
  init_from_behavior: [false, true]
  # not searched here (the zoo config's values): only the thesis's additions are tuned
  cql_alpha: null
  weight_clip: null
  actor_learning_rate: null
  learning_rate: null
