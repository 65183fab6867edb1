# PPO on MinAtar (pip install "pome-rl[minatar]"): the CPU-scale stand-in for Atari.
# MinAtar's five games are 10x10xC boolean grids; the network is the small CNN of
# Young & Tian (2019): one 3x3 conv of 16 channels, a dense layer of 128. Learning rate 1e-3
# (annealed to 0), clip 0.2, value coefficient 0.5: CleanRL's small-env PPO settings with a
# larger step size for the short 500k-step budget.
description: "PPO on MinAtar (CPU-scale stand-in for the Atari table)"
torch_threads: 1  # the small CNN runs fastest on one thread
env:
  id: MinAtar/Breakout-v1
  num_envs: 8
ppo:
  total_timesteps: 500000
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
  target: model_free
