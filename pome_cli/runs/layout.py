"""The layout of a run directory and of a sweep's tree of them: the one place that names
their files.

A run directory holds ``config.yaml`` (the resolved config), ``provenance.json`` (the code
and machine of each start of the run), ``metrics.csv`` (one row per iteration),
``episodes.csv`` (one row per finished game), ``tensorboard/`` and
``checkpoints/{latest,final}.pt``. A sweep puts run ``(preset, env, seed)`` at
``<out>/<preset>/<env>/seed<seed>``. The run, the sweep and the report all find files
through :class:`RunLayout` and :func:`sweep_run_key`.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

CONFIG_FILE = "config.yaml"
PROVENANCE_FILE = "provenance.json"
METRICS_FILE = "metrics.csv"
EPISODES_FILE = "episodes.csv"
TENSORBOARD_DIR = "tensorboard"
CHECKPOINTS_DIR = "checkpoints"
LATEST = "latest"
FINAL = "final"
SEED_DIR = re.compile(r"seed(-?\d+)")
"""The name of a sweep's seed level, ``seed<k>``."""


@dataclass(frozen=True)
class RunLayout:
    """The paths inside one run directory ``root``."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def config(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def provenance(self) -> Path:
        return self.root / PROVENANCE_FILE

    @property
    def metrics(self) -> Path:
        return self.root / METRICS_FILE

    @property
    def episodes(self) -> Path:
        return self.root / EPISODES_FILE

    @property
    def tensorboard(self) -> Path:
        return self.root / TENSORBOARD_DIR

    @property
    def checkpoints(self) -> Path:
        return self.root / CHECKPOINTS_DIR

    def checkpoint(self, which: str) -> Path:
        """``checkpoints/<which>.pt`` (``which`` is :data:`LATEST`, :data:`FINAL` or a name)."""
        return self.checkpoints / f"{which}.pt"

    @property
    def latest(self) -> Path:
        return self.checkpoint(LATEST)

    @property
    def final(self) -> Path:
        return self.checkpoint(FINAL)

    def is_run_dir(self) -> bool:
        """Whether ``root`` is a run directory: it has its ``config.yaml``."""
        return self.config.is_file()

    def is_finished(self) -> bool:
        """Whether the run reached its last step: it has ``checkpoints/final.pt``."""
        return self.final.is_file()


def sweep_run_key(preset: str, env: str, seed: int) -> str:
    """``<preset>/<env>/seed<seed>``: a sweep run's key and its directory below the sweep's."""
    return f"{preset}/{env}/seed{seed}"


def sweep_runs(root: Path) -> Iterator[tuple[str, str, int, Path]]:
    """``(preset, env, seed, path)`` of each run directory in the sweep tree under ``root``.

    In the order of their paths; a directory is a run directory when it has its config file
    (see :meth:`RunLayout.is_run_dir`), whatever state the run is in.
    """
    for config in sorted(Path(root).glob(f"*/*/seed*/{CONFIG_FILE}")):
        path = config.parent
        match = SEED_DIR.fullmatch(path.name)
        if match is not None:
            yield path.parent.parent.name, path.parent.name, int(match.group(1)), path
