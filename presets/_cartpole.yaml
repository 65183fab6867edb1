# The CartPole-v1 protocol of the cartpole-* presets: a base they build on
# (`base: _cartpole`), not a preset to run. A CPU-scale check: CleanRL's ppo.py settings
# (4 envs x 128 steps, clip 0.2, value coefficient 0.5; the rest the schema's defaults)
# with learning rate 1e-3 (annealed to 0) and a shorter budget. Each cartpole-* preset adds
# its description and pome.* settings.
torch_threads: 1  # tiny networks run fastest on one thread
env:
  id: CartPole-v1
  num_envs: 4
ppo:
  total_timesteps: 200000
  learning_rate: 1.0e-3
  clip_coef: 0.2
  vf_coef: 0.5
