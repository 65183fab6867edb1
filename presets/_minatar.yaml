# The MinAtar protocol of the minatar-* presets (pip install -e ".[minatar]"): a base
# they build on (`base: _minatar`), not a preset to run. The CPU-scale stand-in for Atari.
#
# MinAtar's five games are 10x10xC boolean grids; the network is the small CNN of
# Young & Tian (2019): one 3x3 conv of 16 channels, a dense layer of 128. Learning rate 1e-3
# (annealed to 0), clip 0.2, value coefficient 0.5: CleanRL's small-env PPO settings with a
# larger step size for the short 500k-step budget. The rest (8 envs x 128 steps, 4 epochs x
# 4 minibatches, gamma 0.99, GAE 0.95, entropy 0.01, max grad norm 0.5) is the schema's
# defaults. Each minatar-* preset adds its description and pome.* settings.
torch_threads: 1  # the small CNN runs fastest on one thread
env:
  id: MinAtar/Breakout-v1
ppo:
  total_timesteps: 500000
  learning_rate: 1.0e-3
  clip_coef: 0.2
  vf_coef: 0.5
