"""The rollout's policy step of a Gaussian MLP agent in NumPy: :class:`HostGaussianPolicy`.

A one-env MuJoCo rollout runs 2,048 policy steps of one observation each through two 64-64
MLPs, and each step is bound by per-operator overhead, not arithmetic: torch dispatches some
twenty operators (forward, sampling, log-probability, buffer writes), each costing more than
its 17×64 or 64×64 product. This module runs the same function on a float32 NumPy copy of the
weights, taken at the start of each rollout (the weights do not change during one), so a step
costs a few NumPy calls. The PPO update still runs in torch, on the same agent; it recomputes
every log-probability it uses from the stored actions, so the copy only has to agree with the
torch forward to float32 rounding (tested).

The noise ``ε ~ N(0, 1)`` is still drawn from the learner's torch generator, step by step, so
the action stream is the one the torch path draws (and the generator's state is what the
checkpoints keep).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from pome_cli.learning.agents import ActorCritic, GaussianActor

__all__ = ["HostGaussianPolicy"]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _mlp_layers(body: nn.Module) -> list[nn.Linear] | None:
    """The linear layers of ``Linear, Tanh, …, Linear``; ``None`` for any other network."""
    if not isinstance(body, nn.Sequential) or len(body) % 2 == 0:
        return None
    layers = list(body)
    linears = layers[0::2]
    if not all(isinstance(m, nn.Linear) for m in linears):
        return None
    if not all(isinstance(m, nn.Tanh) for m in layers[1::2]):
        return None
    return linears  # type: ignore[return-value]


class HostGaussianPolicy:
    """``[μ, log σ]``, ``V(s)``, a sample ``a = μ + σ·ε`` and ``log π(a)`` in NumPy.

    Args:
        agent: an :class:`~pome_cli.learning.agents.ActorCritic` with an identity trunk, a
            :class:`~pome_cli.learning.agents.GaussianActor` over a tanh MLP and a tanh MLP
            critic, on the CPU (:meth:`supports` says whether it is one).

    Example:
        >>> import gymnasium as gym
        >>> from pome_cli.learning.agents import build_agent
        >>> agent = build_agent(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (2,)))
        >>> host = HostGaussianPolicy(agent)
        >>> host.refresh()
        >>> actions, logprobs, params, values = host.step(
        ...     np.zeros((1, 3), np.float32), np.zeros((1, 2), np.float32))
        >>> actions.shape, logprobs.shape, params.shape, values.shape
        ((1, 2), (1,), (1, 4), (1,))
    """

    def __init__(self, agent: ActorCritic) -> None:
        if not self.supports(agent, torch.device("cpu")):
            raise ValueError("HostGaussianPolicy needs a CPU Gaussian MLP agent (tanh MLPs of "
                             "one depth for the actor and the critic)")
        self.agent = agent
        actor = agent.actor
        assert isinstance(actor, GaussianActor)
        self._actor_layers = _mlp_layers(actor.body) or []
        self._critic_layers = _mlp_layers(agent.critic) or []
        self._layers: list[tuple[np.ndarray, np.ndarray]] = []
        self._action_dim = 0
        self._log_std = np.zeros(0, np.float32)
        self._std = np.zeros(0, np.float32)
        self._log_prob_offset = np.float32(0.0)

    @staticmethod
    def supports(agent: nn.Module, device: torch.device) -> bool:
        """Whether ``agent`` is a CPU Gaussian MLP agent this class can mirror."""
        if not (device.type == "cpu" and isinstance(agent, ActorCritic)
                and isinstance(agent.trunk, nn.Identity)
                and isinstance(agent.actor, GaussianActor)):
            return False
        actor, critic = _mlp_layers(agent.actor.body), _mlp_layers(agent.critic)
        return actor is not None and critic is not None and len(actor) == len(critic)

    def refresh(self) -> None:
        """Copies the agent's current weights (at the start of each rollout).

        The actor and the critic are laid side by side, so one product per layer computes
        both: the first layers' weights concatenated, the later ones block-diagonal (the zero
        blocks add exact zeros), the last giving ``[μ, V]``.
        """
        actor = self.agent.actor
        assert isinstance(actor, GaussianActor)
        pairs = list(zip(self._actor_layers, self._critic_layers, strict=True))
        self._layers = []
        for i, (a, c) in enumerate(pairs):
            wa = a.weight.detach().float().numpy().T
            wc = c.weight.detach().float().numpy().T
            if i == 0:
                weight = np.concatenate([wa, wc], axis=1)
            else:
                weight = np.zeros((wa.shape[0] + wc.shape[0], wa.shape[1] + wc.shape[1]),
                                  np.float32)
                weight[: wa.shape[0], : wa.shape[1]] = wa
                weight[wa.shape[0]:, wa.shape[1]:] = wc
            bias = np.concatenate([a.bias.detach().float().numpy(),
                                   c.bias.detach().float().numpy()])
            self._layers.append((np.ascontiguousarray(weight), bias))
        self._action_dim = int(actor.log_std.numel())
        self._log_std = actor.log_std.detach().float().numpy().copy()
        self._std = np.exp(self._log_std)
        # log π(a) = Σ_d −½ z_d² − log σ_d − ½ log 2π with z = (a − μ)/σ = ε.
        self._log_prob_offset = np.float32(
            -(self._log_std.astype(np.float64).sum() + self._action_dim * _HALF_LOG_2PI))

    def step(
        self, obs: np.ndarray, noise: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(actions, log π(actions), [μ, log σ], V(s))`` at ``obs`` ``(n, d)``, float32,
        with the standard-normal ``noise`` ``(n, D)``: ``a = μ + σ·ε``, unclipped."""
        x = obs.astype(np.float32, copy=False)
        last = len(self._layers) - 1
        for i, (weight, bias) in enumerate(self._layers):
            x = x @ weight
            x += bias
            if i < last:
                np.tanh(x, out=x)
        d = self._action_dim
        mean, values = x[:, :d], x[:, d]
        actions = mean + self._std * noise
        logprobs = self._log_prob_offset - 0.5 * np.einsum("ij,ij->i", noise, noise)
        params = np.concatenate([mean, np.broadcast_to(self._log_std, mean.shape)], axis=-1)
        return actions, logprobs.astype(np.float32, copy=False), params, values
