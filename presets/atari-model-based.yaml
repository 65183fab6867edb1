# Model-based PPO on Atari (Table 2, "PPO model-based"): the TD error is
# Q_b - V(s_t), with the same transition network as POME.
base: _atari
description: "Model-based PPO on Atari: TD error Q_b − V(s_t) (Table 2, 'PPO model-based')"
pome:
  target: model_based
