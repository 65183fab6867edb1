# The MiniGrid protocol of the minigrid-* presets (pip install -e ".[minigrid]"): a base they
# build on (`base: _minigrid`), not a preset to run. The sparse-reward family.
#
# Each env is minigrid's 7x7x3 egocentric view of object, colour and state indices
# (ImgObsWrapper), read as float by rl-starter-files' ACModel (three 2x2 convolutions of
# 16, 32 and 64 channels with a 2x2 max-pool, Linear(64)-Tanh-Linear actor and critic).
# PPO as rl-starter-files' scripts/train.py runs torch-ac's PPOAlgo: 16 envs x 128 steps,
# 4 epochs of minibatches of 256 (8 a rollout), Adam 1e-3 (eps 1e-8, not annealed), clip 0.2
# on the ratio and on the value, value coefficient 0.5 on the unhalved value loss, entropy
# 0.01, gradient norm 0.5, gamma 0.99, GAE 0.95, advantages not normalised; the 128 steps,
# 4 epochs, constant clip, unhalved value loss, entropy, gradient norm, gamma and GAE are the
# schema's defaults. The 200k-step budget is ours. docs/protocols.md gives each value's
# source. Each minigrid-* preset adds its description and pome.* settings.
torch_threads: 1  # the small CNN runs fastest on one thread
env:
  id: MiniGrid-DoorKey-5x5-v0
  num_envs: 16
ppo:
  total_timesteps: 200000
  num_minibatches: 8
  learning_rate: 1.0e-3
  anneal_lr: false
  adam_eps: 1.0e-8
  clip_coef: 0.2
  clip_vloss: true
  vf_coef: 0.5
  norm_adv: false
