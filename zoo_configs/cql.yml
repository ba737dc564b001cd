# CQL(H) hyperparameters in rl-zoo's format (see rcql.yml for the layout). CQL is the RCQL class with
# both of the thesis's additions switched off (relaxation: false, optimality_weighting: false), with
# CORL's CQL defaults: two critics, critic lr 3e-4, actor lr 1e-4 (CORL: 3e-5 to 1e-4), 10 sampled
# actions per proposal, state normalisation (always on in this package's policies), no entropy
# in the Bellman backup (CORL's 3x256 Q networks are 2x256 here, see below). cql_alpha = 5 here
# equals CORL's cql_alpha = 10, which weights a full (not halved) Bellman MSE.

default: &cql-default
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  # two hidden layers of 256 for actor and critics: CORL uses three for Q; two halve the cost of
  # the step on CPU (benchmarks/bench_throughput.py) and are what every benchmark run uses
  policy_kwargs: "dict(net_arch=[256, 256])"
  learning_rate: !!float 3e-4
  actor_learning_rate: !!float 1e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  ent_coef: auto
  backup_entropy: false
  cql_alpha: 5.0
  n_action_samples: 10
  relaxation: false
  optimality_weighting: false
  precision: fp32
  # torch.compile the whole gradient step (true, or a torch.compile mode such as
  # max-autotune-no-cudagraphs); off: on this project's CPUs it gains 7-13% (FINDINGS 5b) for a 1-3 minute compile
  # (benchmarks/FINDINGS.md section 5); try it on a GPU (CUDA graphs)
  compile: false
  # Online fine-tuning after the offline training (rcql-train --finetune-steps N, RCQL.finetune):
  # one gradient step per env step on batches half dataset, half online (RLPD's symmetric
  # sampling), the offline policy acting from the first env step (no random warm-up), the offline
  # penalty weight kept (cql_alpha: null; 0 switches the penalty off). n_timesteps here would make
  # every run fine-tune; --finetune-steps sets it per run.
  finetune:
    offline_fraction: 0.5
    cql_alpha: null
    learning_starts: 0
    train_freq: 1
    gradient_steps: 1
    buffer_size: 1000000

# the shipped dataset, with the same budget as rcql.yml's entry
rcql/hopper/medium-v0:
  <<: *cql-default
  n_timesteps: 3000
  policy_kwargs: "dict(net_arch=[256, 256])"
  n_action_samples: 4

bench/hopper/random-v0:
  # tuned: Optuna study cql-hopper-random (benchmarks/results/tuning/studies.db), trial #11, the best last-3 score of 8 trials: 4.0 (all: 1.1 to 4.0)
  <<: *cql-default
  cql_alpha: 0.5431
  init_from_behavior: true
bench/hopper/medium-v0:
  # tuned: Optuna study cql-hopper-medium (benchmarks/results/tuning/studies.db), trial #1, the best last-3 score of 8 trials: 48.6 (all: 16.9 to 48.6)
  <<: *cql-default
  cql_alpha: 5.0
  init_from_behavior: false
bench/hopper/medium-expert-v0:
  <<: *cql-default
bench/hopper/expert-v0:
  <<: *cql-default
bench/halfcheetah/random-v0:
  # tuned: Optuna study cql-hopper-random (benchmarks/results/tuning/studies.db), trial #11, the best last-3 score of 8 trials: 4.0 (all: 1.1 to 4.0)
  <<: *cql-default
  cql_alpha: 0.5431
  init_from_behavior: true
bench/halfcheetah/medium-v0:
  # tuned: Optuna study cql-hopper-medium (benchmarks/results/tuning/studies.db), trial #1, the best last-3 score of 8 trials: 48.6 (all: 16.9 to 48.6)
  <<: *cql-default
  cql_alpha: 5.0
  init_from_behavior: false
bench/halfcheetah/medium-expert-v0:
  <<: *cql-default
bench/halfcheetah/expert-v0:
  <<: *cql-default
