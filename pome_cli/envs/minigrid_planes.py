"""MiniGrid's index grid as binary planes: the encoding a dynamics model of its observations
learns (docs/algorithm.md, "MiniGrid's observations").

``ImgObsWrapper``'s view is ``(H, W, 3)`` uint8 indices: the object in each cell (11 values,
``unseen`` … ``agent``), its colour (6) and its state (3: open, closed, locked). The indices
are names, not quantities (a key, 5, is not "between" a door, 4, and a ball, 6), so each
channel becomes one binary plane per value: 11 + 6 + 3 = 20 planes of 0/1, the kind of
observation the paper's sigmoid output and the grid model (``wrappers.models.small``'s
``GridDynamicsModel``, as on MinAtar's boolean grids) predict. Pure numpy: no minigrid needed.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MINIGRID_CHANNEL_SIZES", "MINIGRID_PLANES", "minigrid_planes"]

MINIGRID_CHANNEL_SIZES = (11, 6, 3)
"""The values of each channel of the view: minigrid's ``OBJECT_TO_IDX`` (11),
``COLOR_TO_IDX`` (6) and ``STATE_TO_IDX`` (3)."""

MINIGRID_PLANES = sum(MINIGRID_CHANNEL_SIZES)
"""The binary planes of :func:`minigrid_planes`: 20."""


def minigrid_planes(grid: np.ndarray) -> np.ndarray:
    """``(..., H, W, 3)`` object, colour and state indices → ``(..., H, W, 20)`` bool planes:
    plane ``k`` of a cell is whether its object is ``k`` (``k < 11``), its colour is ``k − 11``
    (``11 ≤ k < 17``) or its state is ``k − 17``; each cell has exactly three planes set.

    ``ValueError`` (one line) for a last axis other than 3 or an index out of its channel's
    range (a view with the agent's direction in the state channel, ``FullyObsWrapper``'s)."""
    grid = np.asarray(grid)
    if grid.ndim < 1 or grid.shape[-1] != len(MINIGRID_CHANNEL_SIZES):
        raise ValueError(f"a MiniGrid view has 3 channels on its last axis, got shape {grid.shape}")
    planes = []
    for channel, size in enumerate(MINIGRID_CHANNEL_SIZES):
        index = grid[..., channel].astype(np.int64)
        if index.size and (index.min() < 0 or index.max() >= size):
            bad = index.max() if index.max() >= size else index.min()
            raise ValueError(f"MiniGrid channel {channel} holds indices 0..{size - 1}, got {bad}")
        planes.append(index[..., None] == np.arange(size))
    return np.concatenate(planes, axis=-1)
