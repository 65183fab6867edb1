"""The rollout-level core: :func:`compute_pome`, :class:`DynamicsModelTrainer`, and the wrapper
as a thin recorder over them; plus the channels-last frame model."""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium import spaces
from torch import nn

from tests.helpers import clone_rollout, spy_compute_pome, wrapper_call_state
from tests.toy_envs import ToyVectorEnv
from tests.wrappers.recording import Record, assert_infos_equal, record_rollouts
from wrappers import (
    DynamicsModelTrainer,
    FrameDynamicsModel,
    GridDynamicsModel,
    PomeResult,
    PomeVectorWrapper,
    Rollout,
    build_dynamics_model,
    compute_pome,
)

GAMMA, GAE_LAMBDA, ALPHA = 0.9, 0.8, 0.5
TIMING_KEYS = ("model_train_time_s", "advantage_time_s", "wrapper_time_s")


# --------------------------------------------------------------------------- helpers
class LinearModel(nn.Module):
    """``T̂(s, a) = s W + b_a``, ``r̂ = s·w + c_a`` with seeded weights."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.transition = nn.Parameter(torch.eye(2) + 0.2 * torch.randn(2, 2, generator=gen))
        self.shift = nn.Parameter(0.2 * torch.randn(3, 2, generator=gen))
        self.reward_w = nn.Parameter(0.2 * torch.randn(2, generator=gen))
        self.reward_b = nn.Parameter(0.2 * torch.randn(3, generator=gen))

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        a = actions.long()
        return obs @ self.transition + self.shift[a], obs @ self.reward_w + self.reward_b[a]


def value_fn(obs: torch.Tensor) -> torch.Tensor:
    """Row-wise (so the batch composition cannot change a value's bits)."""
    return 0.7 * obs[:, 0] - 0.4 * obs[:, 1] + 0.1


def assert_rollouts_equal(a: Rollout, b: Rollout) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert (x is None) == (y is None), f.name
        if x is not None:
            assert x.dtype == y.dtype and torch.equal(x, y), f.name


def hand_rollout(k: int = 4, n: int = 3, seed: int = 0) -> Rollout:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(k, n, 2, generator=gen)
    terminated = torch.zeros(k, n, dtype=torch.bool)
    terminated[1, 0] = True
    truncated = torch.zeros(k, n, dtype=torch.bool)
    truncated[2, 1] = True
    valid = torch.ones(k, n, dtype=torch.bool)
    valid[2, 0] = False
    next_obs = torch.randn(k, n, 2, generator=gen)
    return Rollout(
        obs=obs,
        actions=torch.randint(0, 3, (k, n), generator=gen),
        rewards=torch.randn(k, n, generator=gen),
        next_obs=next_obs,
        terminated=terminated,
        truncated=truncated,
        valid=valid,
        values=value_fn(obs.reshape(-1, 2)).reshape(k, n),
        next_values=value_fn(next_obs.reshape(-1, 2)).reshape(k, n),
    )


def kwargs(model: nn.Module | None, target: str = "pome") -> dict[str, Any]:
    return dict(
        value_fn=value_fn,
        dynamics_model=model,
        gamma=GAMMA,
        gae_lambda=GAE_LAMBDA,
        alpha=ALPHA,
        target=target,
        value_batch_size=5,
    )


# ------------------------------------------------------------------------ compute_pome
@pytest.mark.parametrize("target", ["pome", "model_based", "model_free"])
def test_compute_pome_is_pure(target: str) -> None:
    rollout = hand_rollout()
    before = clone_rollout(rollout)
    model = LinearModel()
    params = copy.deepcopy(model.state_dict())
    first = compute_pome(rollout, **kwargs(model, target))
    second = compute_pome(rollout, **kwargs(model, target))
    assert isinstance(first, PomeResult)
    assert_infos_equal(first.as_info(), second.as_info(), skip=TIMING_KEYS)
    assert_rollouts_equal(rollout, before)
    for key, value in model.state_dict().items():
        assert torch.equal(value, params[key])
    assert first.advantages.dtype == torch.float32 and not first.advantages.requires_grad
    assert not bool(first.advantages[~rollout.valid].any())
    # Writing into the result does not reach the inputs.
    first.values.add_(1.0)
    first.valid.fill_(False)
    assert_rollouts_equal(rollout, before)


def test_next_values_none_equals_provided() -> None:
    rollout = hand_rollout()
    provided = compute_pome(rollout, **kwargs(LinearModel()))
    without = compute_pome(dataclasses.replace(rollout, next_values=None), **kwargs(LinearModel()))
    assert_infos_equal(provided.as_info(), without.as_info(), skip=TIMING_KEYS)


def test_compute_pome_arguments() -> None:
    rollout = hand_rollout()
    with pytest.raises(ValueError, match="dynamics_model"):
        compute_pome(rollout, **kwargs(None, "pome"))
    with pytest.raises(ValueError, match="target"):
        compute_pome(rollout, **kwargs(LinearModel(), "pome2"))
    with pytest.raises(ValueError, match="values"):
        compute_pome(dataclasses.replace(rollout, values=rollout.values[:2]), **kwargs(None,
                     "model_free"))
    free = compute_pome(rollout, **kwargs(None, "model_free"))
    assert np.isnan(free.model_loss) and bool(free.discrepancies.isnan().all())
    # A model given to a model-free rollout is evaluated but does not change the advantages.
    with_model = compute_pome(rollout, **kwargs(LinearModel(), "model_free"))
    assert torch.equal(with_model.advantages, free.advantages)
    assert np.isfinite(with_model.model_loss)


def test_to_numpy_types() -> None:
    out = compute_pome(hand_rollout(), **kwargs(LinearModel())).to_numpy()
    assert out["valid"].dtype == np.bool_
    assert all(out[k].dtype == np.float32 for k in ("advantages", "returns", "bonuses"))
    assert all(type(out[k]) is float for k in ("alpha", "model_loss", "discrepancy_median"))


# --------------------------------------------------------------- wrapper = recorder + core
def cycling_actions(step: int, num_envs: int) -> np.ndarray:
    """Env ``i``'s action at ``step`` is ``(step + i) % 3``."""
    return np.array([(step + i) % 3 for i in range(num_envs)])


def record(
    mode: str, target: str, monkeypatch: pytest.MonkeyPatch, rollouts: int = 3
) -> tuple[PomeVectorWrapper, list[Record], list[dict[str, Any]], list[tuple]]:
    """Runs the wrapper; returns it, what the test saw per rollout, the infos, and per
    rollout what the wrapper passed to compute_pome (rollout, model and trainer state)."""
    wrapper = PomeVectorWrapper(
        ToyVectorEnv.forced_actions(mode),
        value_fn,
        num_steps=5,
        gamma=GAMMA,
        gae_lambda=GAE_LAMBDA,
        alpha=ALPHA,
        target=target,
        dynamics_model=None if target == "model_free" else LinearModel(),
        model_lr=0.05,
        model_epochs=2,
        model_minibatches=3,
        value_batch_size=4,
        seed=0,
    )
    captured = spy_compute_pome(monkeypatch, wrapper_call_state(wrapper))
    records, infos, _ = record_rollouts(wrapper, rollouts, cycling_actions)
    return wrapper, records, infos, captured


@pytest.mark.parametrize("mode", ["same_step_object", "next_step"])
@pytest.mark.parametrize("target", ["pome", "model_based", "model_free"])
def test_compute_pome_on_the_recorded_rollout_is_the_wrappers_info(
    mode: str, target: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    wrapper, records, infos, captured = record(mode, target, monkeypatch)
    assert len(captured) == len(infos) == 3
    for rec, info, (rollout, model, trainer_state) in zip(records, infos, captured, strict=True):
        # The rollout is what happened, with the true next states.
        d = rec.arrays()
        np.testing.assert_array_equal(rollout.obs.numpy(), d["obs"])
        np.testing.assert_array_equal(rollout.actions.numpy(), d["actions"])
        np.testing.assert_array_equal(rollout.rewards.numpy(), d["rewards"])
        np.testing.assert_array_equal(rollout.next_obs.numpy(), d["next_obs"])
        np.testing.assert_array_equal(rollout.decisions.numpy(), info["valid"])
        assert rollout.next_values is not None
        # compute_pome on it, with the model as it was, is the wrapper's info.
        result = compute_pome(rollout, **kwargs(model, target))
        assert list(result.as_info()) == list(info)
        assert_infos_equal(result.as_info(), info, skip=(*TIMING_KEYS, "model_train_loss"))
        # And the trainer, from its state then, trains to the wrapper's loss.
        if trainer_state is None:
            assert wrapper.trainer is None and np.isnan(info["model_train_loss"])
            continue
        trainer = DynamicsModelTrainer(LinearModel(seed=9), lr=1.0, epochs=2, minibatches=3)
        trainer.load_state_dict(trainer_state)
        assert trainer.fit(rollout) == info["model_train_loss"]
    if wrapper.trainer is not None:
        for key, value in wrapper.trainer.model.state_dict().items():
            assert torch.equal(trainer.model.state_dict()[key], value)
    assert (~np.stack([info["valid"] for info in infos])).any(), "no invalid step was recorded"


def test_as_info_keys_are_the_wrappers_info_keys(monkeypatch: pytest.MonkeyPatch) -> None:
    _, _, infos, _ = record("same_step_object", "pome", monkeypatch, rollouts=1)
    result = compute_pome(hand_rollout(), **kwargs(LinearModel()))
    assert list(result.as_info()) == list(infos[0])
    assert list(result.to_numpy()) == list(infos[0])
    assert {"advantage_time_s", "model_train_time_s", "wrapper_time_s"} <= set(infos[0])


def test_wrapper_time_is_measured_on_a_rollout_ending_step() -> None:
    wrapper = PomeVectorWrapper(ToyVectorEnv.forced_actions(), value_fn, num_steps=3, seed=0)
    wrapper.reset(seed=0)
    for t in range(3):
        *_, info = wrapper.step(np.zeros(3, dtype=np.int64))
        assert wrapper.last_step_wrapper_time_s >= 0.0
        assert ("pome" in info) == (t == 2)
    result = info["pome"]
    assert wrapper.last_step_wrapper_time_s > 0.0
    assert result["wrapper_time_s"] == wrapper.last_step_wrapper_time_s
    assert result["wrapper_time_s"] >= result["advantage_time_s"] + result["model_train_time_s"]


def test_wrapper_settings_reach_the_trainer() -> None:
    wrapper = PomeVectorWrapper(ToyVectorEnv.forced_actions(), value_fn, num_steps=3,
                                model_lr=1e-3, seed=0, dynamics_model=LinearModel())
    trainer = wrapper.trainer
    assert trainer is not None and trainer.model is wrapper.dynamics_model
    assert wrapper.model_optimizer is trainer.optimizer
    wrapper.model_lr = 3e-3
    assert trainer.lr == 3e-3 and trainer.optimizer.param_groups[0]["lr"] == 3e-3
    wrapper.model_epochs = 0
    wrapper.model_loss_coef = 1.5
    wrapper.autocast_dtype = torch.bfloat16
    assert (trainer.epochs, trainer.loss_coef, trainer.autocast_dtype) == (0, 1.5, torch.bfloat16)
    with pytest.raises(ValueError, match="model_epochs"):
        wrapper.model_epochs = -1
    assert set(wrapper.state_dict()) == {
        "dynamics_model", "model_optimizer", "alpha", "model_lr", "generator"
    }
    free = PomeVectorWrapper(ToyVectorEnv.forced_actions(), value_fn, target="model_free",
                             model_epochs=2)
    assert free.trainer is None and free.model_optimizer is None and free.model_epochs == 2
    free.load_state_dict(free.state_dict())


# ---------------------------------------------------------------------------- trainer
def test_trainer_state_dict_round_trip_gives_identical_training() -> None:
    first, second = hand_rollout(seed=1), hand_rollout(seed=2)
    a = DynamicsModelTrainer(LinearModel(0), lr=0.05, epochs=2, minibatches=2, seed=0)
    a.fit(first)
    state = copy.deepcopy(a.state_dict())
    b = DynamicsModelTrainer(LinearModel(5), lr=0.3, epochs=2, minibatches=2, seed=7)
    b.load_state_dict(state)
    assert b.lr == a.lr
    assert a.fit(second) == b.fit(second)
    for key, value in a.model.state_dict().items():
        assert torch.equal(b.model.state_dict()[key], value)
    assert torch.equal(a.generator.get_state(), b.generator.get_state())


class FedRecorder(LinearModel):
    def __init__(self) -> None:
        super().__init__()
        self.fed: list[torch.Tensor] = []

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        self.fed.append(obs.detach().clone())
        return super().forward(obs, actions)


def test_fit_ignores_invalid_steps() -> None:
    rollout = hand_rollout()
    junk = clone_rollout(rollout)
    invalid = ~rollout.valid
    junk.obs[invalid] = 1e3
    junk.next_obs[invalid] = -1e3
    junk.rewards[invalid] = 1e6
    losses, models = [], []
    for r in (rollout, junk):
        trainer = DynamicsModelTrainer(FedRecorder(), lr=0.05, epochs=3, minibatches=2, seed=0)
        losses.append(trainer.fit(r))
        models.append(trainer.model)
        fed = torch.cat(trainer.model.fed)
        assert fed.shape[0] == 3 * int(rollout.valid.sum())
        assert not bool((fed == 1e3).any())
    assert losses[0] == losses[1] and np.isfinite(losses[0])
    for key, value in models[0].state_dict().items():
        assert torch.equal(models[1].state_dict()[key], value)
    # Nothing valid, or no epochs: no update, NaN, and the RNG is not drawn from.
    nothing = dataclasses.replace(rollout, valid=torch.zeros_like(rollout.valid))
    trainer = DynamicsModelTrainer(LinearModel(), seed=0)
    rng = trainer.generator.get_state()
    params = copy.deepcopy(trainer.model.state_dict())
    assert np.isnan(trainer.fit(nothing))
    trainer.epochs = 0
    assert np.isnan(trainer.fit(rollout))
    assert torch.equal(trainer.generator.get_state(), rng)
    for key, value in trainer.model.state_dict().items():
        assert torch.equal(value, params[key])


def test_fit_trains_outside_inference_mode() -> None:
    trainer = DynamicsModelTrainer(LinearModel(), lr=0.05, epochs=1, minibatches=1, seed=0)
    before = trainer.model.transition.detach().clone()
    with torch.inference_mode():
        rollout = hand_rollout()
        loss = trainer.fit(rollout)
    assert np.isfinite(loss) and not torch.equal(trainer.model.transition, before)


# ------------------------------------------------------------------ channels-last frames
@pytest.mark.parametrize("predict", ["newest", "all"])
def test_channels_last_frame_model_is_the_channels_first_one_permuted(predict: str) -> None:
    torch.manual_seed(0)
    hwc = FrameDynamicsModel((84, 84, 4), 6, predict=predict, layout="HWC")
    chw = FrameDynamicsModel((4, 84, 84), 6, predict=predict)
    chw.load_state_dict(hwc.state_dict())
    gen = torch.Generator().manual_seed(0)
    stacks = torch.randint(0, 256, (3, 84, 84, 4), generator=gen, dtype=torch.uint8)
    nxt = torch.randint(0, 256, (3, 84, 84, 4), generator=gen, dtype=torch.uint8)
    actions = torch.tensor([0, 3, 5])
    with torch.no_grad():
        pred_hwc, reward_hwc = hwc(stacks.float(), actions)
        pred_chw, reward_chw = chw(stacks.permute(0, 3, 1, 2).float(), actions)
        err_hwc, _ = hwc.training_errors(stacks.float(), actions, nxt)
        err_chw, _ = chw.training_errors(
            stacks.permute(0, 3, 1, 2).float(), actions, nxt.permute(0, 3, 1, 2)
        )
    assert pred_hwc.shape == (3, 84, 84, 4) and pred_hwc.is_contiguous()
    assert torch.equal(pred_hwc, pred_chw.permute(0, 2, 3, 1))
    assert torch.equal(reward_hwc, reward_chw)
    assert torch.equal(err_hwc, err_chw)
    if predict == "newest":
        assert torch.equal(pred_hwc[..., :3], stacks[..., 1:].float())


def test_build_dynamics_model_layouts() -> None:
    frames_last = build_dynamics_model(spaces.Box(0, 255, (84, 84, 4), np.uint8),
                                       spaces.Discrete(4))
    assert isinstance(frames_last, FrameDynamicsModel) and frames_last.layout == "HWC"
    frames_first = build_dynamics_model(spaces.Box(0, 255, (4, 84, 84), np.uint8),
                                        spaces.Discrete(4))
    assert isinstance(frames_first, FrameDynamicsModel) and frames_first.layout == "CHW"
    for channels in (4, 6, 10):
        grid = build_dynamics_model(spaces.Box(0, 1, (10, 10, channels), bool), spaces.Discrete(6))
        assert isinstance(grid, GridDynamicsModel)
        binary = spaces.Box(0, 1, (10, 10, channels), np.uint8)
        assert isinstance(build_dynamics_model(binary, spaces.Discrete(6)), GridDynamicsModel)
    with pytest.raises(ValueError, match="dynamics_model"):
        build_dynamics_model(spaces.Box(0, 255, (16, 16, 3), np.uint8), spaces.Discrete(4))
    with pytest.raises(ValueError, match="layout"):
        FrameDynamicsModel((84, 84, 4), 4, layout="NHWC")


def test_wrapper_on_a_channels_last_frame_stack_env() -> None:
    wrapper = PomeVectorWrapper(
        ToyVectorEnv.noise_frames(), lambda obs: obs.mean(dim=(1, 2, 3)) / 255.0, num_steps=4,
        seed=0, model_epochs=1, model_minibatches=2,
    )
    model = wrapper.dynamics_model
    assert isinstance(model, FrameDynamicsModel) and model.layout == "HWC"
    obs, _ = wrapper.reset(seed=0)
    for _ in range(4):
        obs, *_, info = wrapper.step(np.array([1, 2]))
    result = info["pome"]
    assert result["advantages"].shape == (4, 2)
    for key in ("model_loss", "reward_model_loss", "model_train_loss", "discrepancy_median"):
        assert np.isfinite(result[key]), key
    # L_T is summed over the stack in [0, 1] units: at most one per pixel.
    assert 0.0 < result["model_loss"] <= 84 * 84 * 4
    with torch.no_grad():
        pred, _ = model(torch.from_numpy(obs).float(), torch.tensor([0, 1]))
    assert pred.shape == (2, 84, 84, 4)
