algo: grpo
env_id: worldvln/UAVFlow-v0
env_kwargs: {}
preset: small
n_envs: 16
ray_actors: 0
group_size: 4
n_steps: 20
batch_size: 64
n_epochs: 4
learning_rate: 3.0e-05
timesteps: 9600
seed: 0
save_path: runs/grpo-uavflow-small
checkpoint_every: 0
init: pretrained:uavflow-small
algo_kwargs:
  reset_options:
    instructions: mixed
device: auto
tensorboard: false
check_sync: false
world_size: 1
