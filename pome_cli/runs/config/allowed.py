"""The allowed values of the config's choice keys, and why a value is not one of them.

:func:`choices` names every key whose value is one of a few names, with those names; the
checks every :class:`~pome_cli.runs.config.schema.Config` passes as it is built
(:mod:`pome_cli.runs.config.schema`) refuse any other value with a "did you mean"
(:func:`_choice_problem`). The names of ``pome.target``, ``pome.frame_prediction`` and
``pome.model_objective`` are the wrapper's own, from the torch-free ``wrappers.choices``, so a
target added there is accepted, and suggested, here. This module imports nothing of the
config's: the schema builds on it.
"""

from __future__ import annotations

from typing import Any

from pome_cli.runs.suggest import did_you_mean
from wrappers.choices import FRAME_PREDICTIONS, MODEL_FITS, MODEL_OBJECTIVES, TARGETS

SCHEDULES = ("constant", "linear")
"""``ppo.clip_schedule`` and ``pome.alpha_schedule``: held, or annealed linearly to 0."""
PRECISIONS = ("fp32", "bf16", "auto")
"""``precision``: fp32, bf16 autocast, or bf16 where the hardware has it natively."""
DEVICES = ("auto", "cpu", "cuda")
"""``device``, besides ``cuda:N``."""
VECTORIZATIONS = ("sync", "async")
"""``env.vectorization`` of Gymnasium envs."""
CRITIC_TARGETS = ("paper", "model_free")
"""``pome.critic_target``: L_v on the policy's advantage plus V, or on the plain GAE plus V."""
COMPILE_MODES = ("none", "default", "reduce-overhead", "auto")
"""``compile``: eager, ``torch.compile`` (inductor), ``torch.compile`` with CUDA graphs, or
inductor where it can generate code (a C++ compiler on the CPU, Triton on CUDA), else eager."""

MODEL_FIT_MODES = ("auto", *MODEL_FITS)
"""``model_fit``: the wrapper's ``"inline"``, ``"background"`` and ``"process"``, or
``"auto"``: the one that pays here (:func:`pome_cli.runs.runtime.resolve_model_fit`)."""


def choices() -> dict[str, tuple[str, ...]]:
    """The allowed values of every key that names one of a few choices (``pome.target``,
    ``pome.frame_prediction`` and ``pome.model_objective`` are the wrapper's own, from the
    torch-free ``wrappers.choices``).
    """
    return {
        "device": DEVICES,
        "precision": PRECISIONS,
        "compile": COMPILE_MODES,
        "model_fit": MODEL_FIT_MODES,
        "env.vectorization": VECTORIZATIONS,
        "ppo.clip_schedule": SCHEDULES,
        "pome.target": TARGETS,
        "pome.alpha_schedule": SCHEDULES,
        "pome.frame_prediction": FRAME_PREDICTIONS,
        "pome.model_objective": MODEL_OBJECTIVES,
        "pome.critic_target": CRITIC_TARGETS,
    }


def _choice_problem(key: str, value: Any, allowed: tuple[str, ...]) -> str | None:
    """Why ``value`` is not one of ``allowed`` (with a suggestion), or ``None`` when it is."""
    if value in allowed or (key == "device" and str(value).startswith("cuda:")):
        return None
    quoted = ", ".join(f"'{a}'" for a in allowed)
    cuda_n = " (or 'cuda:N')" if key == "device" else ""
    return (f"{key} must be one of {quoted}{cuda_n}, got {value!r}"
            f"{did_you_mean(str(value), allowed)}")
