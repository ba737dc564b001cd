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
  policy_kwargs: "dict(net_arch=[256, 256, 256])"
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
  optimality_weighting: true
  weight_temperature: 10.0
  weight_clip: 20.0
  cluster_size: 50
  behavior_refit_freq: 1000
  behavior_pretrain_steps: 10000
  precision: fp32

# The dataset shipped with the package (30k SAC transitions): the README's main job. Sized to
# finish within minutes on 2 CPU cores; the algorithm's settings are the defaults above.
rcql/hopper/medium-v0:
  <<: *rcql-default
  n_timesteps: 6000
  behavior_pretrain_steps: 1000

# ../shared benchmark datasets (100k transitions each, D4RL-style tiers, see benchmarks/)
bench/hopper/random-v0:
  <<: *rcql-default
bench/hopper/medium-v0:
  <<: *rcql-default
bench/hopper/medium-expert-v0:
  <<: *rcql-default
bench/hopper/expert-v0:
  <<: *rcql-default
  # expert data: a larger relaxation constant C keeps more of the penalty (the thesis's advice)
  relax_log_c: 0.0
bench/halfcheetah/random-v0:
  <<: *rcql-default
bench/halfcheetah/medium-v0:
  <<: *rcql-default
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
