# POME on MinAtar (constant α = 0.1) (pip install -e ".[minatar]"): the CPU-scale stand-in for Atari.
base: _minatar
description: "POME on MinAtar, constant α = 0.1 (only the POME settings differ from minatar-ppo)"
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: constant
