# PPO on MuJoCo (pip install -e ".[mujoco]"): baselines ppo2's MuJoCo settings.
base: _mujoco
description: "PPO on MuJoCo (ppo2's MuJoCo settings, 1M steps)"
pome:
  target: model_free
