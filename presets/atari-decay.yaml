# POME on Atari, alpha annealed linearly from 0.1 to 0 over training (Table 1).
base: _atari
description: "POME on Atari, α 0.1 → 0 linearly (Table 1, 'POME')"
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: linear
