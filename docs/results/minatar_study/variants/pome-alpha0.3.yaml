# The MinAtar study: POME with α = 0.3 (the clip to ±|δ| kept). One change from minatar-pome.
base: minatar-pome
description: "POME on MinAtar, constant α = 0.3"
pome:
  alpha: 0.3
