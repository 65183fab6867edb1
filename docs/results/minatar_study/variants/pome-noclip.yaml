# The MinAtar study: POME without the clip, bonus α·(ε − ε̄) with α = 0.1. One change from
# minatar-pome.
base: minatar-pome
description: "POME on MinAtar, α = 0.1, the bonus not clipped to ±|δ|"
pome:
  clip_bonus: false
