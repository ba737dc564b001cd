# A small grid on the dataset shipped with the package (no download): 3 algorithms x 2 seeds, plus a
# relax_alpha sweep for RCQL, 2,000 gradient steps each: 8 runs, about half an hour on 2 free CPU
# cores (one run per core, see docs/SWEEPS.md for the cost of a step). List the runs first:
#
#   python -m rcql_sb3.sweep sweeps/example.yml --dry-run
#   python -m rcql_sb3.sweep sweeps/example.yml                 # local Ray on this machine's cores
#   python benchmarks/make_results.py --results sweeps/results/example --out sweeps/results/example.md
#
# Keys: datasets, algos, seeds, n_timesteps, eval_freq | n_evaluations, eval_episodes, hyperparams
# (fixed overrides of zoo_configs for every run), grid (parameter lists: one run per combination),
# conf_file, device, cpus_per_run, gpus_per_run, results, log_folder. See docs/SWEEPS.md.
datasets:
  - rcql/hopper/medium-v0
algos:
  rcql:
    grid:
      relax_alpha: [0.5, 1.0]
    hyperparams:
      behavior_pretrain_steps: 1000
  cql: {}
  bc: {}
seeds: [0, 1]
n_timesteps: 2000
n_evaluations: 4
eval_episodes: 5
cpus_per_run: 1
results: sweeps/results/example
log_folder: logs/sweeps/example
