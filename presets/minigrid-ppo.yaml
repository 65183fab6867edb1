# PPO on MiniGrid (pip install -e ".[minigrid]"): rl-starter-files' settings, the
# sparse-reward family's baseline.
base: _minigrid
description: "PPO on MiniGrid (rl-starter-files' network and settings)"
pome:
  target: model_free
