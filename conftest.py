"""Collection settings for the whole repository (pytest runs the doctests of ``wrappers/``)."""

from __future__ import annotations

import importlib.util

collect_ignore: list[str] = []
if importlib.util.find_spec("stable_baselines3") is None:
    # The Stable-Baselines3 adapter is an optional extra: no doctest without it.
    collect_ignore.append("wrappers/sb3.py")
