# PPO on MinAtar (pip install -e ".[minatar]"): the CPU-scale stand-in for Atari.
base: _minatar
description: "PPO on MinAtar (CPU-scale stand-in for the Atari table)"
pome:
  target: model_free
