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

import importlib
from typing import Any

from wrappers.choices import FRAME_PREDICTIONS, MODEL_OBJECTIVES, TARGETS

# Names load on first use (PEP 562), so that ``wrappers.choices`` is importable without torch.
_LAZY = {
    "FORCED_ACTION_KEY": "wrappers.pome_wrapper",
    "DynamicsModelTrainer": "wrappers.model_trainer",
    "FrameDynamicsModel": "wrappers.dynamics_models",
    "GridDynamicsModel": "wrappers.dynamics_models",
    "PomeResult": "wrappers.pome_core",
    "PomeVectorWrapper": "wrappers.pome_wrapper",
    "Rollout": "wrappers.pome_core",
    "VectorDynamicsModel": "wrappers.dynamics_models",
    "build_dynamics_model": "wrappers.dynamics_models",
    "compute_pome": "wrappers.pome_core",
}

__all__ = ["FRAME_PREDICTIONS", "MODEL_OBJECTIVES", "TARGETS", *_LAZY]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'wrappers' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
