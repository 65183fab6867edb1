"""Puts ``bench/`` on ``sys.path``: the probes import the maintained helpers from there.

A probe runs as ``python bench/probes/NAME.py`` (its own folder first on ``sys.path``, as every
bench script finds its neighbours) or is imported by a test with ``bench/probes`` on the path;
either way ``import _bench_path`` before ``from machine import ...`` (``bench/machine.py``) or
``from kernel_roofline import ...`` (``bench/kernel_roofline.py``) makes those importable.
"""

from __future__ import annotations

import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1]
"""The ``bench/`` folder: the maintained benchmarks and their helpers."""

if str(BENCH) not in sys.path:
    sys.path.insert(1, str(BENCH))
