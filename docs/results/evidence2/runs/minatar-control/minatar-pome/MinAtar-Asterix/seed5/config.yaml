description: POME on MinAtar, constant α = 0.1 (only the POME settings differ from
  minatar-ppo)
seed: 5
device: cpu
torch_threads: 1
track: false
wandb_project: pome
wandb_entity: null
checkpoint_every: 25
precision: fp32
channels_last: true
compile: none
host_rollout: true
allow_family_mismatch: false
env:
  id: MinAtar/Asterix-v1
  num_envs: 8
  num_threads: 1
  frame_skip: 4
  frame_stack: 4
  noop_max: 30
  max_episode_frames: null
  repeat_action_probability: 0.0
  clip_rewards: true
  life_loss_terminal: true
  fire_on_life_loss: false
  max_episode_steps: null
  vectorization: sync
  normalize_obs: false
  normalize_reward: false
  obs_clip: 10.0
  reward_clip: 10.0
ppo:
  total_timesteps: 500000
  num_steps: 128
  update_epochs: 4
  num_minibatches: 4
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: 0.001
  anneal_lr: true
  adam_eps: 1.0e-05
  clip_coef: 0.2
  clip_schedule: constant
  clip_vloss: false
  half_value_loss: false
  ent_coef: 0.01
  vf_coef: 0.5
  kl_coef: 0.0
  max_grad_norm: 0.5
  norm_adv: true
  target_kl: null
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: constant
  clip_bonus: true
  model_lr: null
  model_epochs: 4
  model_minibatches: 4
  model_loss_coef: 2.0
  model_max_grad_norm: 0.5
  frame_prediction: newest
  model_objective: paper
  critic_target: paper
# derived: batch_size=1024 minibatch_size=256 num_iterations=488 planned_timesteps=499712
