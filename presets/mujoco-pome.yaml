# POME on MuJoCo, constant α = 0.1 (pip install -e ".[mujoco]"): beyond the paper.
base: _mujoco
description: "POME on MuJoCo, constant α = 0.1 (ppo2's MuJoCo settings, 1M steps)"
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: constant
