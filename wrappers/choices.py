"""The wrapper's named choices, importable without torch (a config validates against them)."""

from __future__ import annotations

TARGETS = ("pome", "model_free", "model_based")
"""What the advantage is built from: POME's bonus-augmented target (Algorithm 1), the
model-free TD target alone (PPO), or the model-based target alone."""

MODEL_OBJECTIVES = ("paper", "reward_driven")
"""How the default dynamics models learn: ``"paper"``, the unified objective's ``c_T·L_T`` with
``L_T`` the squared error summed over the predicted state and ``L_r`` reaching only the reward
head; or ``"reward_driven"``, an ablation (``c_T·(L_T + L_r)`` with ``L_T`` a per-cell mean
and the reward head's gradient reaching the transition's hidden layer, so that ``L_r``
dominates that layer and ε measures mostly reward surprise). Not the paper's; off in every
paper preset."""

FRAME_PREDICTIONS = ("newest", "all")
"""What a frame-stack model predicts: the newest frame (the three known ones are copied), or
all frames of the next stack."""

MODEL_FITS = ("inline", "background", "process")
"""When the wrapper fits its dynamics model to a rollout: ``"inline"``, in the step that ends
the rollout, before it returns; ``"background"``, on a thread of its own, while the learner
updates its policy and collects the next rollout, joined before the model is next used (the
next rollout's bonuses, a checkpoint, a changed setting read back); or ``"process"``, the same
in a worker process (for models whose fit holds Python's GIL). All three fit the same model
to the same data in the same order: the same numbers."""

DEFERRED_MODEL_FITS = ("background", "process")
"""The ``MODEL_FITS`` that run beside the learner and are joined later."""
