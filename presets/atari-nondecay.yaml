# POME on Atari with a constant alpha = 0.1 (Table 2, "POME non-decay").
base: _atari
description: "POME on Atari, constant α = 0.1 (Table 2, 'POME non-decay')"
pome:
  target: pome
  alpha: 0.1
  alpha_schedule: constant
