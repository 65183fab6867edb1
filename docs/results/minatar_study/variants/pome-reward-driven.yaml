# The MinAtar study: POME with the dynamics model of before the fidelity fix (the reward head
# on the transition's hidden layer with its gradient, L_T a per-cell mean, c_T·(L_T + L_r)),
# so that L_r dominates and ε measures mostly reward surprise. One change from minatar-pome.
base: minatar-pome
description: "POME on MinAtar, α = 0.1, the reward-driven dynamics model (before the fidelity fix)"
pome:
  model_objective: reward_driven
