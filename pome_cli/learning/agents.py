"""Actor-critic networks: Nature CNN for frames, a small CNN for MinAtar grids, rl-starter-files'
``ACModel`` for MiniGrid's index grids, MLPs.

Each agent maps float observations in their own units to ``(policy parameters, value)`` with
``forward``; ``get_value`` is the critic alone (the POME wrapper's ``value_fn``). The policy
parameters are the logits of a categorical policy (``Discrete`` actions), or ``[μ, log σ]`` of
a diagonal Gaussian (1-d ``Box`` actions): :attr:`ActorCritic.distribution` says which
(:mod:`pome_cli.learning.distributions`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from pome_cli.learning.distributions import (
    CATEGORICAL,
    DIAGONAL_GAUSSIAN,
    PolicyDistribution,
)
from wrappers.tensor_layout import convolution_input

__all__ = ["ActorCritic", "GaussianActor", "build_agent", "check_spaces", "layer_init",
           "minigrid_embedding_size"]


def layer_init(layer: nn.Module, std: float = math.sqrt(2), bias_const: float = 0.0) -> nn.Module:
    """Orthogonal weights with gain ``std`` and constant bias (ppo2's initialisation)."""
    nn.init.orthogonal_(layer.weight, std)  # type: ignore[arg-type]
    nn.init.constant_(layer.bias, bias_const)  # type: ignore[arg-type]
    return layer


class InputScaledConv2d(nn.Conv2d):
    """``Conv2d`` of ``x / input_scale``, computed as ``conv(x, W / input_scale)``.

    The same function and parameters as scaling the input first, without a pass over it.
    """

    def __init__(self, *args: Any, input_scale: float = 1.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.input_scale = input_scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._conv_forward(x, self.weight / self.input_scale, self.bias)


class GaussianActor(nn.Module):
    """A diagonal Gaussian policy head: ``μ = body(h)`` and a state-independent ``log σ``
    parameter (initialised to 0, as in ppo2 and CleanRL); outputs ``[μ, log σ]``, ``(B, 2D)``."""

    def __init__(self, body: nn.Module, action_dim: int) -> None:
        super().__init__()
        self.body = body
        self.log_std = nn.Parameter(torch.zeros(action_dim))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        mean = self.body(h)
        return torch.cat([mean, self.log_std.expand_as(mean)], dim=-1)


class ActorCritic(nn.Module):
    """A shared ``trunk``, then the policy ``actor`` and the value ``critic``.

    The CNNs share their convolutional trunk and dense layer and have linear heads (the
    A3C/PPO architecture the paper uses); the MLP for vector observations has an identity
    trunk and separate actor and critic networks (as in CleanRL's ``ppo.py``).

    Precision: under bf16 autocast only ``trunk[:fp32_start]`` (the convolutions) runs in
    bf16. The layers from ``trunk[fp32_start]`` on and both heads run in float32 on float32
    inputs, with autocast switched off, so ``V(s)`` and the logits are float32 numbers, not
    bf16 numbers cast up: POME's ε compares values of nearby states, and bf16's 8 significant
    bits flip the sign of ``ε − ε̄`` on a share of samples (README, "Precision").
    """

    def __init__(
        self,
        trunk: nn.Sequential | nn.Identity,
        actor: nn.Module,
        critic: nn.Module,
        *,
        channels_last_input: bool = False,
        fp32_start: int = 0,
        distribution: PolicyDistribution = CATEGORICAL,
    ) -> None:
        super().__init__()
        self.distribution = distribution
        """The policy's distribution family over the parameters ``forward`` returns."""
        self.trunk = trunk
        self.actor = actor
        self.critic = critic
        self.channels_last_input = channels_last_input
        self.fp32_start = fp32_start
        self.memory_format = torch.contiguous_format

    def use_channels_last(self) -> ActorCritic:
        """Runs the convolutions in channels-last layout (the same function, laid out for speed)."""
        self.memory_format = torch.channels_last
        return self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def _layers(self) -> tuple[list[nn.Module], list[nn.Module]]:
        if isinstance(self.trunk, nn.Sequential):
            layers = list(self.trunk)
            return layers[: self.fp32_start], layers[self.fp32_start :]
        return [], [self.trunk]

    def _features(self, obs: torch.Tensor) -> torch.Tensor:
        """The trunk's output, float32: the bf16-capable layers, then the float32 ones."""
        if self.channels_last_input:
            obs = obs.permute(0, 3, 1, 2)
        frames = obs.dim() == 4
        x = convolution_input(obs, self.memory_format) if frames else obs.float()
        low, full = self._layers()
        for layer in low:
            x = layer(x)
        with torch.autocast(x.device.type, enabled=False):
            x = x.float()
            for layer in full:
                x = layer(x)
        return x

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Policy parameters ``(B, P)`` (logits, or ``[μ, log σ]``) and values ``(B,)``,
        float32."""
        h = self._features(obs)
        with torch.autocast(h.device.type, enabled=False):
            return self.actor(h), self.critic(h).squeeze(-1)

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        """``V(s)``, shape ``(B,)``, float32."""
        h = self._features(obs)
        with torch.autocast(h.device.type, enabled=False):
            return self.critic(h).squeeze(-1)


def _nature_cnn(obs_shape: tuple[int, ...], num_actions: int) -> ActorCritic:
    channels, height, width = obs_shape
    convs = nn.Sequential(
        # The frames' 1/255 scaling is folded into the first kernel.
        layer_init(InputScaledConv2d(channels, 32, 8, stride=4, input_scale=255.0)),
        nn.ReLU(),
        layer_init(nn.Conv2d(32, 64, 4, stride=2)),
        nn.ReLU(),
        layer_init(nn.Conv2d(64, 64, 3, stride=1)),
        nn.ReLU(),
        nn.Flatten(),
    )
    with torch.no_grad():
        flat = convs(torch.zeros(1, channels, height, width)).shape[1]
    trunk = nn.Sequential(convs, layer_init(nn.Linear(flat, 512)), nn.ReLU())
    return ActorCritic(
        trunk,
        layer_init(nn.Linear(512, num_actions), std=0.01),
        layer_init(nn.Linear(512, 1), std=1.0),
        fp32_start=1,
    )


def _minatar_cnn(obs_shape: tuple[int, ...], num_actions: int) -> ActorCritic:
    height, width, channels = obs_shape
    trunk = nn.Sequential(
        layer_init(nn.Conv2d(channels, 16, 3, stride=1)),
        nn.ReLU(),
        nn.Flatten(),
        layer_init(nn.Linear(16 * (height - 2) * (width - 2), 128)),
        nn.ReLU(),
    )
    return ActorCritic(
        trunk,
        layer_init(nn.Linear(128, num_actions), std=0.01),
        layer_init(nn.Linear(128, 1), std=1.0),
        channels_last_input=True,
        fp32_start=3,
    )


def _row_normalised(layer: nn.Linear) -> nn.Linear:
    """rl-starter-files' ``init_params`` of a linear layer: each row of weights drawn from
    N(0, 1) and scaled to unit norm, bias 0."""
    with torch.no_grad():
        layer.weight.normal_(0.0, 1.0)
        layer.weight /= layer.weight.pow(2).sum(1, keepdim=True).sqrt()
        layer.bias.zero_()
    return layer


def minigrid_embedding_size(height: int, width: int) -> int:
    """The features of :func:`_minigrid_cnn`'s trunk on an ``height × width`` view: 64 on
    MiniGrid's 7×7 (rl-starter-files' ``((n-1)//2-2)*((m-1)//2-2)*64``)."""
    return ((height - 1) // 2 - 2) * ((width - 1) // 2 - 2) * 64


def _minigrid_cnn(obs_shape: tuple[int, ...], num_actions: int) -> ActorCritic:
    """rl-starter-files' ``ACModel`` (``model.py``, without memory or text): on the
    ``(H, W, C)`` index grid as float, Conv(C→16, 2×2), ReLU, MaxPool 2×2, Conv(16→32, 2×2),
    ReLU, Conv(32→64, 2×2), ReLU, flattened; separate actor and critic heads
    Linear(·, 64)–Tanh–Linear. Initialised as there: PyTorch's default for the
    convolutions, :func:`_row_normalised` linear layers."""
    height, width, channels = obs_shape
    trunk = nn.Sequential(
        nn.Conv2d(channels, 16, 2),
        nn.ReLU(),
        nn.MaxPool2d(2),
        nn.Conv2d(16, 32, 2),
        nn.ReLU(),
        nn.Conv2d(32, 64, 2),
        nn.ReLU(),
        nn.Flatten(),
    )
    features = minigrid_embedding_size(height, width)

    def head(out: int) -> nn.Sequential:
        return nn.Sequential(_row_normalised(nn.Linear(features, 64)), nn.Tanh(),
                             _row_normalised(nn.Linear(64, out)))

    return ActorCritic(trunk, head(num_actions), head(1), channels_last_input=True,
                       fp32_start=len(trunk))


def _mlp_body(obs_dim: int, out: int, std: float, hidden: int = 64) -> nn.Sequential:
    """64-64 tanh with orthogonal initialisation (√2), the output layer's gain ``std``."""
    return nn.Sequential(
        layer_init(nn.Linear(obs_dim, hidden)),
        nn.Tanh(),
        layer_init(nn.Linear(hidden, hidden)),
        nn.Tanh(),
        layer_init(nn.Linear(hidden, out), std=std),
    )


def _mlp(obs_dim: int, num_actions: int) -> ActorCritic:
    return ActorCritic(nn.Identity(), _mlp_body(obs_dim, num_actions, 0.01),
                       _mlp_body(obs_dim, 1, 1.0))


def _gaussian_mlp(obs_dim: int, action_dim: int) -> ActorCritic:
    """Separate actor and critic MLPs (ppo2's and CleanRL's MuJoCo network): the actor's mean
    head at gain 0.01, the critic's at 1, a state-independent ``log σ``."""
    actor = GaussianActor(_mlp_body(obs_dim, action_dim, 0.01), action_dim)
    return ActorCritic(nn.Identity(), actor, _mlp_body(obs_dim, 1, 1.0),
                       distribution=DIAGONAL_GAUSSIAN)


def check_spaces(
    observation_space: spaces.Space, action_space: spaces.Space, *, family: str | None = None
) -> None:
    """Raises ``ValueError`` (one line naming the space) for a pair of single-env spaces no
    agent of :func:`build_agent` takes: observations other than a ``Box`` of 1 or 3
    dimensions (``Tuple``, ``Dict``, ``Discrete``, ...) or frames too small for the CNN,
    actions other than ``Discrete`` (from 0) or a bounded 1-d ``Box`` (with 1-d
    observations); ``family="minigrid"``: observations other than ``(H, W, C)`` grids of at
    least 5×5."""
    if isinstance(action_space, spaces.Box):
        check_box_actions(observation_space, action_space)
        return
    if not isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"the learner supports Discrete and 1-d Box action spaces, got {action_space}"
        )
    if int(action_space.start) != 0:
        raise ValueError(
            f"the learner supports Discrete actions that start at 0, got {action_space}"
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(f"the learner supports Box observations only, got {observation_space}")
    shape = observation_space.shape
    if family == "minigrid":
        if len(shape) != 3 or min(shape[:2]) < 5:
            raise ValueError(
                "the MiniGrid CNN reads observations as (height, width, channels) grids of at "
                f"least 5x5 (ImgObsWrapper's view), got shape {shape}"
            )
        return
    if len(shape) not in (1, 3):
        raise ValueError(
            "the learner supports Box observations of 1 dimension (vectors) or 3 (frames, "
            f"grids), got shape {shape}"
        )
    if len(shape) == 3 and observation_space.dtype == np.uint8 and min(shape[1:]) < 36:
        raise ValueError(
            "the Nature CNN reads uint8 observations as frames (channels, height, width) of "
            f"at least 36x36, got shape {shape}"
        )
    if len(shape) == 3 and observation_space.dtype != np.uint8 and min(shape[:2]) < 3:
        raise ValueError(
            "the grid CNN reads observations as grids (height, width, channels) of at least "
            f"3x3, got shape {shape}"
        )


def check_box_actions(observation_space: spaces.Space, action_space: spaces.Box) -> None:
    """Raises ``ValueError`` (one line) for a ``Box`` action space the learner cannot drive."""
    if len(action_space.shape) != 1:
        raise ValueError(
            f"the learner supports 1-d Box actions only, got shape {action_space.shape}"
        )
    if not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
        unbounded = int((~np.isfinite(action_space.low) | ~np.isfinite(action_space.high)).sum())
        raise ValueError(
            "the learner needs a bounded Box action space (it clips the Gaussian's samples "
            f"to the bounds), got {unbounded} of {action_space.shape[0]} dimensions with an "
            "infinite (inf) bound"
        )
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        shape = getattr(observation_space, "shape", None)
        raise ValueError(
            "Box actions are supported with 1-d Box observations only, got "
            f"{type(observation_space).__name__} observations of shape {shape}"
        )


def build_agent(
    observation_space: spaces.Space, action_space: spaces.Space, *, family: str | None = None
) -> ActorCritic:
    """The network for a pair of single-env spaces: ``Discrete`` actions (a CNN for frames
    and grids, an MLP for vectors), or 1-d bounded ``Box`` actions with vector observations
    (a Gaussian MLP); ``ValueError`` for other spaces (:func:`check_spaces`). ``family``
    (an :class:`~pome_cli.envs.factory.EnvSpec`'s): ``"minigrid"`` gives rl-starter-files'
    ``ACModel`` (MiniGrid's index grids are uint8, as frames are); any other, the network
    the spaces choose."""
    check_spaces(observation_space, action_space, family=family)
    assert isinstance(observation_space, spaces.Box)
    if isinstance(action_space, spaces.Box):
        return _gaussian_mlp(observation_space.shape[0], action_space.shape[0])
    assert isinstance(action_space, spaces.Discrete)
    shape = observation_space.shape
    n = int(action_space.n)
    if family == "minigrid":
        return _minigrid_cnn(shape, n)
    if len(shape) == 3 and observation_space.dtype == np.uint8:
        return _nature_cnn(shape, n)
    if len(shape) == 3:
        return _minatar_cnn(shape, n)
    return _mlp(shape[0], n)
