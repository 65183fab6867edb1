"""Fitting RND's predictor and ICM's models: the loss falls on a fixed batch, the target
network never moves, and a trainer restored from its state continues exactly."""

from __future__ import annotations

import copy

import gymnasium as gym
import pytest
import torch

from wrappers.intrinsic.bonus_trainer import BonusBatch, BonusTrainer, ICMLoss, RNDLoss
from wrappers.intrinsic.encoders import UnsupportedObservationSpace, observation_kind
from wrappers.intrinsic.icm import ICMNetworks
from wrappers.intrinsic.rnd import RNDNetworks
from wrappers.intrinsic.running_stats import RunningMeanStd

GRID = gym.spaces.Box(0, 10, (7, 7, 3), dtype="uint8")
ACTIONS = gym.spaces.Discrete(7)


def batch(seed: int, n: int = 64) -> BonusBatch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 11, (n, 7, 7, 3), generator=g).float()
    next_obs = torch.randint(0, 11, (n, 7, 7, 3), generator=g).float()
    return BonusBatch(obs, torch.randint(0, 7, (n,), generator=g), next_obs)


def rnd_trainer(seed: int = 0) -> BonusTrainer:
    nets = RNDNetworks(GRID, torch.Generator().manual_seed(seed), feature_dim=32)
    rms = RunningMeanStd(shape=(7, 7, 3))
    rms.update(batch(99, 256).next_obs)
    return BonusTrainer(RNDLoss(nets, rms, update_proportion=1.0),
                        torch.Generator().manual_seed(seed), lr=1e-3, epochs=4, minibatches=4)


def icm_trainer(seed: int = 0) -> BonusTrainer:
    nets = ICMNetworks(GRID, ACTIONS, torch.Generator().manual_seed(seed), feature_dim=16)
    return BonusTrainer(ICMLoss(nets), torch.Generator().manual_seed(seed), lr=1e-3)


@pytest.mark.parametrize("make", [rnd_trainer, icm_trainer], ids=["rnd", "icm"])
def test_fitting_lowers_the_loss_on_a_fixed_batch(make):
    trainer = make()
    data = batch(1)
    first = trainer.fit(data)["loss"]
    for _ in range(6):
        last = trainer.fit(data)["loss"]
    assert last < 0.7 * first


def test_rnd_target_network_stays_fixed():
    trainer = rnd_trainer()
    nets = trainer.loss.networks
    before = [p.clone() for p in nets.target.parameters()]
    trainer.fit(batch(1))
    assert all(torch.equal(a, b) for a, b in zip(before, nets.target.parameters(), strict=True))
    assert not any(p.requires_grad for p in nets.target.parameters())


@pytest.mark.parametrize("make", [rnd_trainer, icm_trainer], ids=["rnd", "icm"])
def test_a_restored_trainer_continues_exactly(make):
    straight = make()
    straight.fit(batch(1))
    saved = copy.deepcopy(straight.state_dict())
    straight.fit(batch(2))
    restored = make(seed=5)          # other weights, generator and optimizer until loaded
    restored.load_state_dict(saved)
    restored.fit(batch(2))
    for a, b in zip(
        straight.loss.networks.parameters(), restored.loss.networks.parameters(), strict=True
    ):
        assert torch.equal(a, b)


def test_spaces_without_an_encoder_are_refused():
    assert observation_kind(gym.spaces.Box(-1, 1, (4,))) == "vector"
    with pytest.raises(UnsupportedObservationSpace, match="84, 84"):
        observation_kind(gym.spaces.Box(0, 255, (84, 84, 3), dtype="uint8"))
    with pytest.raises(UnsupportedObservationSpace):
        observation_kind(gym.spaces.Discrete(3))
    with pytest.raises(ValueError, match="Discrete action"):
        ICMNetworks(GRID, gym.spaces.Box(-1, 1, (2,)), torch.Generator())
