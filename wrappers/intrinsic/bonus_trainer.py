"""Fitting a reward-level bonus's networks to a rollout: RND's predictor, ICM's three models.

:class:`BonusTrainer` owns the networks' Adam optimizer and the minibatch generator, and fits
them to one rollout's valid transitions at a time, after the rollout's bonuses were computed
with them (as :class:`wrappers.DynamicsModelTrainer` does for POME's model). The loss is the
bonus's own: :class:`RNDLoss` or :class:`ICMLoss`.

CleanRL's ``ppo_rnd_envpool.py`` steps the predictor in the PPO update's minibatches with one
Adam over the agent's and the predictor's parameters and one gradient-norm clip over both.
Adam's update of a parameter depends only on that parameter's gradients, so an Adam of its
own at the same learning rate, over the same epochs and minibatches, takes the same steps; only
the clip is the predictor's own here. The predictor reads the next observation that its bonus
was computed on (CleanRL's minibatches read the rollout's current observations).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import nn

from wrappers.intrinsic.icm import ICMNetworks, forward_loss, icm_loss, inverse_loss
from wrappers.intrinsic.rnd import RNDNetworks, rnd_input, rnd_predictor_loss, update_mask
from wrappers.intrinsic.running_stats import RunningMeanStd
from wrappers.validation import check_int, check_optional_positive, check_positive

__all__ = ["BonusBatch", "BonusTrainer", "ICMLoss", "RNDLoss"]


@dataclass
class BonusBatch:
    """Transitions, flattened: ``obs`` ``s``, ``actions`` ``a``, ``next_obs`` the true ``s'``."""

    obs: torch.Tensor
    actions: torch.Tensor
    next_obs: torch.Tensor

    def rows(self, index: torch.Tensor) -> BonusBatch:
        return BonusBatch(self.obs[index], self.actions[index], self.next_obs[index])


class BonusLoss(Protocol):
    networks: nn.Module

    def __call__(self, batch: BonusBatch, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """The minibatch's terms; ``"loss"`` is the one minimised."""


class RNDLoss:
    """The predictor's loss on ``update_proportion`` of each minibatch's samples, its input
    normalised by ``obs_rms`` (frozen during the fit)."""

    def __init__(self, networks: RNDNetworks, obs_rms: RunningMeanStd,
                 update_proportion: float = 0.25) -> None:
        self.networks = networks
        self.obs_rms = obs_rms
        self.update_proportion = check_positive("update_proportion", update_proportion)

    def __call__(self, batch: BonusBatch, generator: torch.Generator) -> dict[str, torch.Tensor]:
        predicted, target = self.networks(rnd_input(batch.next_obs, self.obs_rms))
        mask = update_mask(predicted.shape[0], self.update_proportion, generator)
        loss = rnd_predictor_loss(predicted, target, mask.to(predicted.device))
        return {"loss": loss}


class ICMLoss:
    """``(1 − β) L_I + β L_F`` on each minibatch."""

    def __init__(self, networks: ICMNetworks, beta: float = 0.2) -> None:
        self.networks = networks
        self.beta = beta

    def __call__(self, batch: BonusBatch, generator: torch.Generator) -> dict[str, torch.Tensor]:
        next_features, predicted, logits = self.networks(batch.obs, batch.actions, batch.next_obs)
        l_f = forward_loss(predicted, next_features)
        l_i = inverse_loss(logits, batch.actions)
        return {"loss": icm_loss(l_i, l_f, self.beta), "forward_loss": l_f,
                "inverse_loss": l_i}


class BonusTrainer:
    """Adam (``eps = 1e-5``) on a bonus's loss, ``epochs`` passes of ``minibatches`` each.

    Args:
        loss: :class:`RNDLoss` or :class:`ICMLoss`; its ``networks`` are trained.
        generator: shuffles the minibatches and draws RND's update mask (CPU).
        lr: the learning rate (a learner may anneal :attr:`lr`).
        epochs: passes over each rollout (0: no update).
        minibatches: minibatches per pass.
        max_grad_norm: clip the networks' gradient norm to this, or ``None``.
    """

    def __init__(self, loss: BonusLoss, generator: torch.Generator, *, lr: float = 1e-3,
                 epochs: int = 4, minibatches: int = 4,
                 max_grad_norm: float | None = 0.5) -> None:
        self.loss = loss
        self.generator = generator
        self.epochs = check_int("epochs", epochs, minimum=0)
        self.minibatches = check_int("minibatches", minibatches)
        self.max_grad_norm = check_optional_positive("max_grad_norm", max_grad_norm)
        self.parameters = [p for p in loss.networks.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.parameters, lr=check_positive("lr", lr), eps=1e-5)

    @property
    def lr(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])

    @lr.setter
    def lr(self, value: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = value

    def fit(self, batch: BonusBatch) -> dict[str, float]:
        """Trains on ``batch``; returns each term's mean over the minibatches."""
        count = batch.obs.shape[0]
        size = max(1, count // self.minibatches)
        totals: dict[str, float] = {}
        steps = 0
        with torch.enable_grad(), torch.inference_mode(False):
            batch = BonusBatch(batch.obs.clone(), batch.actions.clone(), batch.next_obs.clone())
            for _ in range(self.epochs):
                order = torch.randperm(count, generator=self.generator).to(batch.obs.device)
                for start in range(0, size * self.minibatches, size):
                    terms = self.loss(batch.rows(order[start:start + size]), self.generator)
                    self.optimizer.zero_grad(set_to_none=True)
                    terms["loss"].backward()
                    if self.max_grad_norm is not None:
                        nn.utils.clip_grad_norm_(self.parameters, self.max_grad_norm)
                    self.optimizer.step()
                    for name, value in terms.items():
                        totals[name] = totals.get(name, 0.0) + float(value.detach())
                    steps += 1
        return {name: value / steps for name, value in totals.items()} if steps else {}

    def state_dict(self) -> dict[str, Any]:
        return {"networks": self.loss.networks.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.loss.networks.load_state_dict(state["networks"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
