"""POME as a Gymnasium vector-env wrapper: drop it into any PPO loop.

Depends on numpy, torch and gymnasium only (:mod:`wrappers.sb3` on Stable-Baselines3 too).

* :class:`PomeVectorWrapper`: records rollouts and emits POME advantages in ``info``; a thin
  adapter over the pieces below (:mod:`wrappers.sb3`'s ``PomeCallback`` is another).
* :func:`compute_pome` (:mod:`wrappers.pome_core`): the pure rollout-level core, a
  :class:`Rollout` in, a :class:`PomeResult` out (:mod:`wrappers.pome_data`); for loops that
  record rollouts themselves, with :class:`RolloutRecorder` (:mod:`wrappers.recorder`) or
  their own buffers.
* :class:`DynamicsModelTrainer` (:mod:`wrappers.model_trainer`): fits the dynamics model to a
  :class:`Rollout`.
* :mod:`wrappers.pome_math`: the paper's equations, one function each.
* :mod:`wrappers.models`: the default ``(r̂, T̂)`` models and :func:`build_dynamics_model`.
* :mod:`wrappers.validation`: the argument checks; :mod:`wrappers.choices`: the named
  choices (importable without torch).
* :mod:`wrappers.intrinsic`: the reward-level exploration bonuses beside POME (RND, ICM) on
  one intrinsic-critic plumbing, with their own vector wrappers (``RNDVectorWrapper``,
  ``ICMVectorWrapper``), stackable with :class:`PomeVectorWrapper`.
"""

from __future__ import annotations

import importlib
from typing import Any

from wrappers.choices import FRAME_PREDICTIONS, MODEL_OBJECTIVES, TARGETS

# Names load on first use (PEP 562), so that ``wrappers.choices`` is importable without torch.
_LAZY = {
    "FORCED_ACTION_KEY": "wrappers.recorder",
    "DynamicsModelTrainer": "wrappers.model_trainer",
    "FrameDynamicsModel": "wrappers.models",
    "GridDynamicsModel": "wrappers.models",
    "PomeResult": "wrappers.pome_data",
    "PomeVectorWrapper": "wrappers.pome_wrapper",
    "Rollout": "wrappers.pome_data",
    "RolloutRecorder": "wrappers.recorder",
    "VectorDynamicsModel": "wrappers.models",
    "build_dynamics_model": "wrappers.models",
    "compute_pome": "wrappers.pome_core",
}

__all__ = ["FRAME_PREDICTIONS", "MODEL_OBJECTIVES", "TARGETS", *_LAZY]

# Not in ``__all__``: ``from wrappers import *`` needs no Stable-Baselines3.
_LAZY["PomeCallback"] = "wrappers.sb3"


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'wrappers' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
