# POME on CartPole-v1, α annealed linearly from 0.1 to 0 as in the paper's POME (Table 1's,
# as atari-decay): a CPU-scale check. Its last 20 games average 500 on seeds 1-5; with α held
# at 0.1 (pome.alpha_schedule=constant) seed 1's average 272 (docs/results/first_run/).
base: _cartpole
description: "POME on CartPole-v1, α 0.1 → 0 linearly (CPU-scale check)"
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: linear
