"""POME as a Gymnasium vector-env wrapper: drop it into any PPO loop.

Depends on numpy, torch and gymnasium only.

* :class:`PomeVectorWrapper`: records rollouts and emits POME advantages in ``info``.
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
from wrappers.pome_wrapper import TARGETS, PomeVectorWrapper

__all__ = [
    "TARGETS",
    "FrameDynamicsModel",
    "GridDynamicsModel",
    "PomeVectorWrapper",
    "VectorDynamicsModel",
    "build_dynamics_model",
]
