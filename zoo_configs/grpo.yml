# rl_zoo3 hyperparameters for GRPO (WorldVLN stage 2), one key per env id.
#   sb3-worldvln zoo train --algo grpo --env worldvln/UAVFlow-v0 -conf zoo_configs/grpo.yml
# n_steps is the longest group episode in segments (the env's max_segments, 20 by default);
# n_envs must be a multiple of group_size. Schedules as in rl_zoo3: lin_<initial value>.
#
# Stage 1 first: start from an SFT (or PPO) checkpoint with the same policy_kwargs; GRPO then also
# uses it as the reference policy. Add to an entry:
#   callback:
#     - sb3_worldvln.grpo.InitFromCheckpoint:
#         path: runs/sft/model.zip

worldvln/UAVFlow-v0:
  n_envs: 16
  n_timesteps: !!float 2e5
  policy: 'WorldVLNPolicy'
  policy_kwargs: "dict(preset='small')"
  learning_rate: lin_3e-5
  n_steps: 20
  n_rounds: 1
  group_size: 4
  batch_size: 64
  n_epochs: 4
  gamma: 0.9
  clip_range: 0.2
  kl_coef: 0.04
  max_grad_norm: 0.5
  advantage_mode: 'segment'
  traj_weight: 0.2
  task_weight: 0.7
  ref_weight: 0.1

worldvln/IndoorUAV-v0:
  n_envs: 16
  n_timesteps: !!float 2e5
  policy: 'WorldVLNPolicy'
  policy_kwargs: "dict(preset='small')"
  learning_rate: lin_3e-5
  n_steps: 20
  n_rounds: 1
  group_size: 4
  batch_size: 64
  n_epochs: 4
  gamma: 0.9
  clip_range: 0.2
  kl_coef: 0.04
  max_grad_norm: 0.5
  advantage_mode: 'segment'
  traj_weight: 0.2
  task_weight: 0.7
  ref_weight: 0.1

# Instruction-conditioned highway-env tasks: (K, 2) segments (acceleration, steering), episodes of
# at most 10 segments (DrivingConfig.max_segments).
worldvln/HighwayInstruct-v0:
  n_envs: 8
  n_timesteps: !!float 1e5
  policy: 'WorldVLNPolicy'
  policy_kwargs: "dict(preset='small')"
  learning_rate: lin_3e-5
  n_steps: 10
  group_size: 4
  batch_size: 32
  n_epochs: 4
  gamma: 0.9
  clip_range: 0.2
  kl_coef: 0.04
  max_grad_norm: 0.5
  advantage_mode: 'segment'

worldvln/ParkingInstruct-v0:
  n_envs: 8
  n_timesteps: !!float 1e5
  policy: 'WorldVLNPolicy'
  policy_kwargs: "dict(preset='small')"
  learning_rate: lin_3e-5
  n_steps: 10
  group_size: 4
  batch_size: 32
  n_epochs: 4
  gamma: 0.9
  clip_range: 0.2
  kl_coef: 0.04
  max_grad_norm: 0.5
  advantage_mode: 'segment'
