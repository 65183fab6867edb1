# POME on CartPole-v1 (constant α = 0.1): a CPU-scale check (CleanRL's ppo.py settings, a shorter budget).
description: "POME on CartPole-v1, constant α = 0.1 (CPU-scale check)"
torch_threads: 1  # tiny networks run fastest on one thread
env:
  id: CartPole-v1
  num_envs: 4
ppo:
  total_timesteps: 200000
  num_steps: 128
  update_epochs: 4
  num_minibatches: 4
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: 1.0e-3
  anneal_lr: true
  clip_coef: 0.2
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: constant
