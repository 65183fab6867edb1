"""The feature networks the reward-level bonuses build on, by observation space.

* small channels-last grids ``(H, W, C)``, ``H, W ≤ 16`` (MiniGrid's 7×7×3 view, MinAtar's
  10×10×C): the MiniGrid baselines' convolutions (rl-starter-files' ``ACModel``: conv 2×2 to
  16, max-pool 2×2, conv 2×2 to 32, conv 2×2 to 64), flattened;
* 1-d ``Box`` vectors: two ``Linear`` layers of 64;
* anything else is refused with :class:`UnsupportedObservationSpace`.

Initialisation is orthogonal (gain √2, biases 0), drawn from the ``torch.Generator`` passed
in: no global random state.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from torch import nn

__all__ = ["UnsupportedObservationSpace", "build_encoder", "init_orthogonal", "observation_kind"]


class UnsupportedObservationSpace(ValueError):
    """A bonus was asked for on an observation space it has no encoder for."""


def observation_kind(space: gym.Space) -> str:
    """``"grid"`` or ``"vector"``; raises :class:`UnsupportedObservationSpace` otherwise."""
    if isinstance(space, gym.spaces.Box):
        if len(space.shape) == 1:
            return "vector"
        if len(space.shape) == 3 and space.shape[0] <= 16 and space.shape[1] <= 16:
            return "grid"
    raise UnsupportedObservationSpace(
        f"the exploration bonuses encode 1-d Box vectors and small channels-last grids "
        f"(H, W, C) with H, W <= 16 (MiniGrid, MinAtar), not {space}")


def init_orthogonal(
    module: nn.Module, generator: torch.Generator, gain: float = np.sqrt(2)
) -> None:
    """Orthogonal weights of ``gain`` and zero biases for every conv and linear layer."""
    for layer in module.modules():
        if isinstance(layer, (nn.Conv2d, nn.Linear)):
            nn.init.orthogonal_(layer.weight, gain, generator=generator)
            nn.init.zeros_(layer.bias)


class GridEncoder(nn.Module):
    """The MiniGrid baselines' convolutions over a channels-last grid, flattened."""

    def __init__(self, shape: tuple[int, int, int], activation: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        channels = shape[2]
        self.net = nn.Sequential(
            nn.Conv2d(channels, 16, 2), activation(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 2), activation(),
            nn.Conv2d(32, 64, 2), activation(),
            nn.Flatten(),
        )
        with torch.no_grad():
            self.out_features = int(self.net(torch.zeros(1, channels, shape[0], shape[1])).shape[1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.float().permute(0, 3, 1, 2))


class VectorEncoder(nn.Module):
    """Two ``Linear`` layers of 64 with ``activation``."""

    def __init__(self, size: int, activation: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(size, 64), activation(), nn.Linear(64, 64), activation())
        self.out_features = 64

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.float())


def build_encoder(space: gym.Space, activation: type[nn.Module] = nn.ReLU) -> nn.Module:
    """The encoder for ``space``; its ``out_features`` is the width of what it returns."""
    kind = observation_kind(space)
    assert isinstance(space, gym.spaces.Box)
    if kind == "grid":
        return GridEncoder(space.shape, activation)  # type: ignore[arg-type]
    return VectorEncoder(int(space.shape[0]), activation)
