"""The wrapper's named choices, importable without torch (a config validates against them)."""

from __future__ import annotations

TARGETS = ("pome", "model_free", "model_based")
"""What the advantage is built from: POME's bonus-augmented target (Algorithm 1), the
model-free TD target alone (PPO), or the model-based target alone."""

FRAME_PREDICTIONS = ("newest", "all")
"""What a frame-stack model predicts: the newest frame (the three known ones are copied), or
all frames of the next stack."""
