# rl_zoo3 hyperparameters for PPO with the WorldVLN policy, one key per env id (the MLP baseline with
# the same settings is ppo_mlp.yml).
#   sb3-worldvln zoo train --algo ppo --env worldvln/UAVFlow-v0 -conf zoo_configs/ppo.yml
# The policy is named by its dotted path, which rl_zoo3 imports.

worldvln/UAVFlow-v0:
  n_envs: 16
  n_timesteps: !!float 2e5
  policy: 'sb3_worldvln.policy.WorldVLNPolicy'
  policy_kwargs: "dict(preset='small')"
  learning_rate: lin_3e-4
  n_steps: 32
  batch_size: 64
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5

worldvln/IndoorUAV-v0:
  n_envs: 16
  n_timesteps: !!float 2e5
  policy: 'sb3_worldvln.policy.WorldVLNPolicy'
  policy_kwargs: "dict(preset='small')"
  learning_rate: lin_3e-4
  n_steps: 32
  batch_size: 64
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5

# Instruction-conditioned highway-env tasks: (K, 2) segments (acceleration, steering), episodes of
# at most 10 segments (DrivingConfig.max_segments).
worldvln/HighwayInstruct-v0:
  n_envs: 8
  n_timesteps: !!float 1e5
  policy: 'sb3_worldvln.policy.WorldVLNPolicy'
  policy_kwargs: "dict(preset='small')"
  learning_rate: lin_3e-4
  n_steps: 32
  batch_size: 64
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5

worldvln/ParkingInstruct-v0:
  n_envs: 8
  n_timesteps: !!float 1e5
  policy: 'sb3_worldvln.policy.WorldVLNPolicy'
  policy_kwargs: "dict(preset='small')"
  learning_rate: lin_3e-4
  n_steps: 32
  batch_size: 64
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
