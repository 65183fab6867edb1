# PPO on Atari: the paper's baseline ("PPO" in Tables 1 and 2).
# baselines ppo2's Atari settings with the POME paper's coefficients: 10M agent steps,
# 8 envs x 128 steps, 4 epochs, Adam 2.5e-4 annealed linearly to 0 (eps 1e-5), clip 0.1
# annealed with it, entropy 0.01, c_v = 1, max grad norm 0.5, FIRE after a lost life,
# NoFrameskip-v4's episode cap. The paper's "mini-batch size is 128x8" is the batch of one
# update (8 envs x 128 steps = 1024 samples); as in ppo2 it is split into 4 minibatches of
# 256 for each of the 4 epochs.
description: "PPO on Atari (the paper's baseline): ppo2 settings, c_v = 1"
precision: fp32  # bf16 is not yet shown not to cost learning on Atari (README)
env:
  id: Seaquest
  num_envs: 8
  fire_on_life_loss: true  # ppo2's FireResetEnv over EpisodicLifeEnv
ppo:
  total_timesteps: 10000000
  num_steps: 128
  update_epochs: 4
  num_minibatches: 4
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: 2.5e-4
  anneal_lr: true
  adam_eps: 1.0e-5
  clip_coef: 0.1
  clip_schedule: linear  # ppo2's Atari script: cliprange = 0.1·f
  clip_vloss: false  # the paper's L_v is unclipped (ppo2 clips it)
  ent_coef: 0.01
  vf_coef: 1.0
  kl_coef: 0.0
  max_grad_norm: 0.5
pome:
  target: model_free
