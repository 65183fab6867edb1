"""pome: a minimal PPO learner and CLI around :class:`wrappers.PomeVectorWrapper`."""

from __future__ import annotations

__version__ = "0.1.0"
