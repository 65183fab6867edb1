# The MinAtar study: POME with α = 1.0 (the clip to ±|δ| kept). One change from minatar-pome.
base: minatar-pome
description: "POME on MinAtar, constant α = 1.0"
pome:
  alpha: 1.0
