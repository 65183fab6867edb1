"""Reward-level exploration bonuses beside POME: RND and ICM, on one intrinsic-critic plumbing.

POME acts on the advantage, through the task's own critic (:mod:`wrappers.pome_core`). A
reward-level bonus instead adds an intrinsic reward ``r^int`` with a critic of its own; the
policy follows ``c_ext Â^ext + c_int Â^int``. Depends on numpy, torch and gymnasium only.

* :mod:`wrappers.intrinsic.returns`: the intrinsic critic's equations (non-episodic GAE, the
  returns, the unclipped value loss, the combined advantage), shared by both bonuses.
* :mod:`wrappers.intrinsic.running_stats`: the running mean/std and the per-env discounted
  sum that normalise the bonus.
* :mod:`wrappers.intrinsic.rnd`: Random Network Distillation (Burda et al. 2018).
* :mod:`wrappers.intrinsic.icm`: the Intrinsic Curiosity Module (Pathak et al. 2017).
* :mod:`wrappers.intrinsic.encoders`: the feature networks, by observation space.
"""
