# PPO on Atari: the paper's baseline ("PPO" in Tables 1 and 2).
base: _atari
description: "PPO on Atari (the paper's baseline): ppo2 settings, c_v = 1"
pome:
  target: model_free
