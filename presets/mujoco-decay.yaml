# POME on MuJoCo, α annealed linearly from 0.1 to 0 (pip install -e ".[mujoco]").
base: _mujoco
description: "POME on MuJoCo, α 0.1 → 0 linearly (ppo2's MuJoCo settings, 1M steps)"
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: linear
