# Behavior cloning hyperparameters in rl-zoo's format (see rcql.yml for the layout): deterministic BC
# (MSE of tanh(mean) against the data actions) on normalised states, with CORL's BC defaults; the BC
# column of the thesis's table.

default: &bc-default
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  policy_kwargs: "dict(net_arch=[256, 256])"
  learning_rate: !!float 3e-4
  batch_size: 256

# the shipped dataset, with the same budget as rcql.yml's entry
rcql/hopper/medium-v0:
  <<: *bc-default
  n_timesteps: 3000

bench/hopper/random-v0:
  <<: *bc-default
bench/hopper/medium-v0:
  <<: *bc-default
bench/hopper/medium-expert-v0:
  <<: *bc-default
bench/hopper/expert-v0:
  <<: *bc-default
bench/halfcheetah/random-v0:
  <<: *bc-default
bench/halfcheetah/medium-v0:
  <<: *bc-default
bench/halfcheetah/medium-expert-v0:
  <<: *bc-default
bench/halfcheetah/expert-v0:
  <<: *bc-default
