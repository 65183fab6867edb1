# PPO on CartPole-v1: a CPU-scale sanity check of the learner.
base: _cartpole
description: "PPO on CartPole-v1 (CPU-scale check of the learner)"
pome:
  target: model_free
