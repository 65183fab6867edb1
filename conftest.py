"""Collection settings for the whole repository (pytest runs the doctests of ``wrappers/``)."""

from __future__ import annotations

import importlib.util

collect_ignore: list[str] = []
if importlib.util.find_spec("stable_baselines3") is None:
    # The Stable-Baselines3 adapter, the package wrappers/sb3/, is an optional extra: no
    # doctest of it without SB3.
    collect_ignore.append("wrappers/sb3")
