# POME on CartPole-v1 (constant α = 0.1): a CPU-scale check.
base: _cartpole
description: "POME on CartPole-v1, constant α = 0.1 (CPU-scale check)"
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: constant
