# RCQL hyperparameters in rl-zoo's format: one top-level entry per task (a Minari dataset id, or a
# gymnasium env id), each complete on its own; `default` is used for a task with no entry.
# Shared values come from the `default` anchor with YAML's merge key (`<<: *rcql-default`).
# Symbols (thesis): learning_rate = eta_Q, actor_learning_rate = eta_pi, cql_alpha = eta,
# relax_alpha = alpha_r, relax_log_c = log C (null: log rho, the uniform density on [-1, 1]^|A|),
# weight_temperature = tau of the optimality weights w, cluster_size = |C(i)| max.
# Override anything from the command line: rcql-train --algo rcql --dataset ID -params cql_alpha:10

default: &rcql-default
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  # two hidden layers of 256 for actor and critics: CORL uses three for Q; two halve the cost of
  # the step on CPU (benchmarks/bench_throughput.py) and are what every benchmark run uses
  policy_kwargs: "dict(net_arch=[256, 256])"
  learning_rate: !!float 3e-4
  actor_learning_rate: !!float 1e-4
  behavior_lr: !!float 1e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  ent_coef: auto
  backup_entropy: false
  cql_alpha: 5.0
  n_action_samples: 10
  relaxation: true
  relax_alpha: 1.0
  relax_log_c: null
  # how k enters the penalty (README "Algorithm"): weighted | logits_mean
  penalty_form: weighted
  optimality_weighting: true
  weight_temperature: 10.0
  weight_clip: 20.0
  cluster_size: 50
  behavior_refit_freq: 1000
  behavior_pretrain_steps: 10000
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
    # null keeps the offline switches: k from the frozen pi_beta', weights on the dataset's samples
    relaxation: null
    optimality_weighting: null
    learning_starts: 0
    train_freq: 1
    gradient_steps: 1
    buffer_size: 1000000

# The dataset shipped with the package (30k SAC transitions): the README's main job (`make demo`),
# sized to train in about 4 minutes on one CPU core: 2x256 networks, 4 sampled actions per proposal,
# a short behavior pre-training. C = 1 (log C = 0, a stronger penalty than rho) kept the critics
# steadier than C = rho in this short run.
rcql/hopper/medium-v0:
  <<: *rcql-default
  n_timesteps: 3000
  policy_kwargs: "dict(net_arch=[256, 256])"
  n_action_samples: 4
  behavior_pretrain_steps: 1000
  relax_log_c: 0.0

# ../shared benchmark datasets (100k transitions each, D4RL-style tiers, see benchmarks/)
bench/hopper/random-v0:
  # tuned: Optuna study rcql-hopper-random (benchmarks/results/tuning/studies.db), trial #11, the best last-3 score of 8 trials: 6.8 (all: 2.4 to 6.8)
  <<: *rcql-default
  relax_alpha: 0.8818
  relax_log_c: null
  weight_temperature: 7.609
  init_from_behavior: true
bench/hopper/medium-v0:
  # tuned: Optuna study rcql-hopper-medium (benchmarks/results/tuning/studies.db), trial #7, the best last-3 score of 8 trials: 55.2 (all: 34.0 to 55.2)
  <<: *rcql-default
  relax_alpha: 0.4626
  relax_log_c: 2.0
  weight_temperature: 34.03
  init_from_behavior: false
bench/hopper/medium-expert-v0:
  <<: *rcql-default
bench/hopper/expert-v0:
  <<: *rcql-default
  # expert data: a larger relaxation constant C keeps more of the penalty (the thesis's advice)
  relax_log_c: 0.0
bench/halfcheetah/random-v0:
  # tuned: Optuna study rcql-hopper-random (benchmarks/results/tuning/studies.db), trial #11, the best last-3 score of 8 trials: 6.8 (all: 2.4 to 6.8)
  <<: *rcql-default
  relax_alpha: 0.8818
  relax_log_c: null
  weight_temperature: 7.609
  init_from_behavior: true
bench/halfcheetah/medium-v0:
  # tuned: Optuna study rcql-hopper-medium (benchmarks/results/tuning/studies.db), trial #7, the best last-3 score of 8 trials: 55.2 (all: 34.0 to 55.2)
  <<: *rcql-default
  relax_alpha: 0.4626
  relax_log_c: 2.0
  weight_temperature: 34.03
  init_from_behavior: false
bench/halfcheetah/medium-expert-v0:
  <<: *rcql-default
bench/halfcheetah/expert-v0:
  <<: *rcql-default
  relax_log_c: 0.0

# Minari's MuJoCo datasets (`minari download mujoco/hopper/medium-v0`)
mujoco/hopper/medium-v0:
  <<: *rcql-default
mujoco/hopper/expert-v0:
  <<: *rcql-default
  relax_log_c: 0.0
mujoco/halfcheetah/medium-v0:
  <<: *rcql-default
mujoco/halfcheetah/expert-v0:
  <<: *rcql-default
  relax_log_c: 0.0
mujoco/walker2d/medium-v0:
  <<: *rcql-default
mujoco/walker2d/expert-v0:
  <<: *rcql-default
  relax_log_c: 0.0
