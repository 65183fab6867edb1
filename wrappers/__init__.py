"""POME as a Gymnasium vector-env wrapper: drop it into any PPO loop.

Depends on numpy, torch and gymnasium only.

* :class:`PomeVectorWrapper`: records rollouts and emits POME advantages in ``info``; a thin
  recorder over the two pieces below.
* :func:`compute_pome` (:mod:`wrappers.pome_core`): the pure rollout-level core, a
  :class:`Rollout` in, a :class:`PomeResult` out; for loops that record rollouts themselves.
* :class:`DynamicsModelTrainer` (:mod:`wrappers.model_trainer`): fits the dynamics model to a
  :class:`Rollout`.
* :mod:`wrappers.pome_math`: the paper's equations, one function each.
* :mod:`wrappers.dynamics_models`: the default ``(r̂, T̂)`` models.
"""

from __future__ import annotations

from wrappers.dynamics_models import (
    FrameDynamicsModel,
    GridDynamicsModel,
    VectorDynamicsModel,
    build_dynamics_model,
)
from wrappers.model_trainer import DynamicsModelTrainer
from wrappers.pome_core import TARGETS, PomeResult, Rollout, compute_pome
from wrappers.pome_wrapper import FORCED_ACTION_KEY, PomeVectorWrapper

__all__ = [
    "FORCED_ACTION_KEY",
    "TARGETS",
    "DynamicsModelTrainer",
    "FrameDynamicsModel",
    "GridDynamicsModel",
    "PomeResult",
    "PomeVectorWrapper",
    "Rollout",
    "VectorDynamicsModel",
    "build_dynamics_model",
    "compute_pome",
]
