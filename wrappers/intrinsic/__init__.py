"""Reward-level exploration bonuses beside POME: RND and ICM, on one intrinsic-critic plumbing.

POME acts on the advantage, through the task's own critic (:mod:`wrappers.pome_core`). A
reward-level bonus instead adds an intrinsic reward ``r^int`` with a critic of its own; the
policy follows ``c_ext Â^ext + c_int Â^int``. Depends on numpy, torch and gymnasium only.

* :class:`RNDVectorWrapper` and :class:`ICMVectorWrapper` (:mod:`wrappers.intrinsic.bonus_wrappers`,
  on :class:`IntrinsicBonusWrapper` in :mod:`wrappers.intrinsic.wrapper`): record rollouts
  and emit the bonus (and, with an intrinsic critic, its advantages and returns) in
  ``info["intrinsic"]``; they stack with :class:`wrappers.PomeVectorWrapper`.
* :func:`compute_rnd` and :func:`compute_icm` (:mod:`wrappers.intrinsic.core`): the pure
  rollout-level functions, a :class:`wrappers.Rollout` in, an :class:`IntrinsicResult` out
  (:mod:`wrappers.intrinsic.result`); :func:`random_agent_obs_stats`
  (:mod:`wrappers.intrinsic.random_agent`) starts RND's observation statistics.
* :class:`BonusTrainer` (:mod:`wrappers.intrinsic.bonus_trainer`): fits a bonus's networks.
* :mod:`wrappers.intrinsic.returns`: the intrinsic critic's equations (non-episodic GAE, the
  returns, the unclipped value loss, the combined advantage), shared by both bonuses.
* :mod:`wrappers.intrinsic.running_stats`: the running mean/std and the per-env discounted
  sum that normalise the bonus.
* :mod:`wrappers.intrinsic.rnd`: Random Network Distillation (Burda et al. 2018).
* :mod:`wrappers.intrinsic.icm`: the Intrinsic Curiosity Module (Pathak et al. 2017).
* :mod:`wrappers.intrinsic.encoders`: the feature networks, by observation space.
"""

from __future__ import annotations

import importlib
from typing import Any

# Names load on first use (PEP 562), as in ``wrappers``: importing the package costs nothing
# until a name is used.
_LAZY = {
    "BonusBatch": "wrappers.intrinsic.bonus_trainer",
    "BonusTrainer": "wrappers.intrinsic.bonus_trainer",
    "DiscountedReturnFilter": "wrappers.intrinsic.running_stats",
    "ICMLoss": "wrappers.intrinsic.bonus_trainer",
    "ICMNetworks": "wrappers.intrinsic.icm",
    "ICMVectorWrapper": "wrappers.intrinsic.bonus_wrappers",
    "INTRINSIC_DIAGNOSTICS": "wrappers.intrinsic.result",
    "IntrinsicBonusWrapper": "wrappers.intrinsic.wrapper",
    "IntrinsicResult": "wrappers.intrinsic.result",
    "RNDLoss": "wrappers.intrinsic.bonus_trainer",
    "RNDNetworks": "wrappers.intrinsic.rnd",
    "RNDVectorWrapper": "wrappers.intrinsic.bonus_wrappers",
    "RunningMeanStd": "wrappers.intrinsic.running_stats",
    "UnsupportedObservationSpace": "wrappers.intrinsic.encoders",
    "bonus_batch": "wrappers.intrinsic.core",
    "compute_icm": "wrappers.intrinsic.core",
    "compute_rnd": "wrappers.intrinsic.core",
    "intrinsic_result": "wrappers.intrinsic.core",
    "merge_observations": "wrappers.intrinsic.core",
    "random_agent_obs_stats": "wrappers.intrinsic.random_agent",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'wrappers.intrinsic' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
