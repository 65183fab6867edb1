"""POME with continuous (``Box``) actions: the wrapper, the core and the trainer.

The same checks as the discrete paths get (:mod:`tests.wrappers.test_wrapper_reference`,
:mod:`tests.wrappers.test_pome_core`), on :meth:`ToyVectorEnv.affine_box`, a tiny deterministic
vector env with a ``Box(-1, 1, (d,))`` action whose transition and reward depend on the action
vector:

* every array field of ``info["pome"]`` against an independent float64 numpy reference of the
  paper's equations (it never calls :mod:`wrappers.pome_math`), with a known affine model
  ``T̂(s, a) = s M + a U + b``, ``r̂(s, a) = s·m + a·u + c`` of the float action vector, in all
  three autoreset flavours, with terminations and truncations inside rollouts (a truncation
  bootstraps ``V`` at the true final observation);
* the rollout the wrapper hands to :func:`~wrappers.compute_pome` holds the action vectors
  exactly as passed to ``step()``, float32 ``(k, n, d)``, and the core and the trainer on that
  rollout reproduce the wrapper's info;
* the default :class:`~wrappers.VectorDynamicsModel` of a ``Box`` action space learns the
  env's dynamics through :class:`~wrappers.DynamicsModelTrainer`, better than any predictor
  that ignores the action can.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from gymnasium import spaces
from torch import nn

from tests.helpers import spy_compute_pome, wrapper_call_state
from tests.paper_reference import ARRAY_FIELDS, SCALAR_FIELDS, paper_quantities
from tests.toy_envs import MODES, Schedule, ToyVectorEnv, alternating
from tests.wrappers.recording import (
    ActionFn,
    Record,
    assert_infos_equal,
    record_rollouts,
    truncation_final_and_reset_obs,
)
from tests.wrappers.test_wrapper_reference import (
    SCHEDULES,
    CountingValueFn,
    value_np,
)
from wrappers import (
    DynamicsModelTrainer,
    PomeVectorWrapper,
    Rollout,
    VectorDynamicsModel,
    build_dynamics_model,
    compute_pome,
)

GAMMA = 0.9
GAE_LAMBDA = 0.8
ALPHA = 0.5
NUM_STEPS = 5
NUM_ROLLOUTS = 5
NUM_ENVS = len(SCHEDULES)
ACTION_DIM = 2
TIMING_KEYS = ("model_train_time_s", "advantage_time_s", "wrapper_time_s")


def box_env(mode: str, schedules: tuple[Schedule, ...] = SCHEDULES, **kwargs: Any) -> ToyVectorEnv:
    """:meth:`ToyVectorEnv.affine_box`; in ``"same_step_dense"`` without a ``_final_obs`` mask
    (as the discrete reference test runs it)."""
    return ToyVectorEnv.affine_box(mode, schedules, final_obs_mask=False, **kwargs)


def box_actions(step: int, num_envs: int, action_dim: int = ACTION_DIM) -> np.ndarray:
    """A fixed, varied sequence of action vectors in ``[-1, 1]^d``, float64 ``(n, d)``."""
    i = np.arange(num_envs)[:, None]
    j = np.arange(action_dim)[None, :]
    return np.sin(1.3 * step + 0.7 * i + 2.1 * j + 0.4 * i * j)


# ------------------------------------------------------------------- known r̂ and T̂
M = np.array([[0.7, 0.1], [-0.2, 0.85]])
U = np.array([[0.4, -0.3], [0.1, 0.5]])
B_T = np.array([0.05, 0.2])
M_R = np.array([0.9, -0.4])
U_R = np.array([0.3, -0.5])
C_R = -0.1


def model_np(obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``T̂(s, a) = s M + a U + b`` and ``r̂(s, a) = s·m + a·u + c`` in float64."""
    s = np.asarray(obs, dtype=np.float64)
    a = np.asarray(actions, dtype=np.float64)
    return s @ M + a @ U + B_T, s @ M_R + a @ U_R + C_R


class AffineBoxModel(nn.Module):
    """The same hand-set ``(T̂, r̂)`` in torch; no trainable parameters. It checks that the
    actions it is given are float32 vectors, one row per observation."""

    def __init__(self) -> None:
        super().__init__()
        for name, value in (("m", M), ("u", U), ("b", B_T), ("m_r", M_R), ("u_r", U_R)):
            self.register_buffer(name, torch.tensor(value, dtype=torch.float32))

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        assert actions.dtype == torch.float32, actions.dtype
        assert actions.shape == (obs.shape[0], ACTION_DIM), actions.shape
        return obs @ self.m + actions @ self.u + self.b, obs @ self.m_r + actions @ self.u_r + C_R


class ExactBoxModel(nn.Module):
    """:meth:`ToyVectorEnv.affine_box`'s own transition and reward, from the action given."""

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        p, q, u = (torch.from_numpy(c) for c in ToyVectorEnv.box_coefficients(ACTION_DIM))
        s, a = obs.double(), actions.double()
        nxt = torch.stack([0.8 * s[:, 0] + a @ p + 0.25, 0.9 * s[:, 1] + a @ q + 0.3], 1)
        reward = s[:, 0] - 0.5 * s[:, 1] + a @ u - 0.1 * (a * a).sum(1)
        return nxt.float(), reward.float()


class LinearBoxModel(nn.Module):
    """A trainable ``T̂(s, a) = s W + a V + b``, ``r̂ = s·w + a·v + c`` with seeded weights."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(seed)

        def param(*shape: int) -> nn.Parameter:
            return nn.Parameter(0.2 * torch.randn(*shape, generator=gen))

        self.w, self.v, self.b = param(2, 2), param(ACTION_DIM, 2), param(2)
        self.w_r, self.v_r, self.c_r = param(2), param(ACTION_DIM), param(())

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        nxt = obs + obs @ self.w + actions @ self.v + self.b
        return nxt, obs @ self.w_r + actions @ self.v_r + self.c_r


def make_wrapper(mode: str, **kwargs: Any) -> PomeVectorWrapper:
    options: dict[str, Any] = {
        "num_steps": NUM_STEPS,
        "gamma": GAMMA,
        "gae_lambda": GAE_LAMBDA,
        "alpha": ALPHA,
        "dynamics_model": AffineBoxModel(),
        "model_epochs": 0,
        "seed": 0,
    }
    env = kwargs.pop("env", None) or box_env(mode)
    value_fn = kwargs.pop("value_fn", None) or CountingValueFn()
    options.update(kwargs)
    return PomeVectorWrapper(env, value_fn, **options)


def run(
    wrapper: PomeVectorWrapper, num_rollouts: int, actions_fn: ActionFn = box_actions
) -> tuple[list[Record], list[dict[str, Any]]]:
    """Runs ``num_rollouts`` rollouts of ``actions_fn(step, n)``; returns what the test saw per
    rollout (the true next states included) and the ``info["pome"]`` dicts."""
    records, results, _ = record_rollouts(wrapper, num_rollouts, actions_fn)
    return records, results


# ------------------------------------------------------------------------- the reference
def reference(rec: Record) -> dict[str, Any]:
    """The paper's quantities for one rollout, in float64, straight from the equations."""
    d = rec.arrays()
    d["actions"] = d["actions"].astype(np.float64)
    return paper_quantities(
        d, value_np, model_np, gamma=GAMMA, gae_lambda=GAE_LAMBDA, alpha=ALPHA
    )


def assert_matches_reference(result: dict[str, Any], ref: dict[str, Any]) -> None:
    valid = ref["valid"]
    np.testing.assert_array_equal(result["valid"], valid)
    for name in ARRAY_FIELDS:
        got = result[name]
        assert got.dtype == np.float32 and got.shape == valid.shape, name
        assert np.isfinite(got).all(), name
        np.testing.assert_allclose(got[valid], ref[name][valid], rtol=1e-5, atol=1e-5, err_msg=name)
    invalid = ~valid
    for name in ("advantages", "pome_td_errors", "bonuses"):
        np.testing.assert_array_equal(result[name][invalid], 0.0, err_msg=name)
    np.testing.assert_allclose(result["values"], ref["values"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(result["returns"][invalid], ref["values"][invalid], atol=1e-5)
    for name in SCALAR_FIELDS:
        assert isinstance(result[name], float), name
        np.testing.assert_allclose(result[name], ref[name], rtol=1e-5, atol=1e-5, err_msg=name)
    assert result["alpha"] == ALPHA
    assert np.isnan(result["model_train_loss"])  # frozen model: no training


# ------------------------------------------------------------------ against the reference
@pytest.mark.parametrize("mode", MODES)
def test_every_field_matches_the_paper_with_box_actions(mode: str) -> None:
    wrapper = make_wrapper(mode)
    assert isinstance(wrapper.single_action_space, spaces.Box)
    records, results = run(wrapper, NUM_ROLLOUTS)
    for rec, result in zip(records, results, strict=True):
        assert_matches_reference(result, reference(rec))
    wrapper.close()


@pytest.mark.parametrize("mode", MODES)
def test_the_box_scenario_covers_every_case(mode: str) -> None:
    """The rollouts hold what the reference test is meant to exercise."""
    records, results = run(make_wrapper(mode), NUM_ROLLOUTS)
    arrays = [rec.arrays() for rec in records]
    terminated = np.stack([a["terminated"] for a in arrays])  # (rollouts, k, n)
    truncated = np.stack([a["truncated"] for a in arrays])
    valid = np.stack([a["valid"] for a in arrays])
    # Episodes terminate and truncate inside rollouts, and some end on a rollout's last step.
    assert terminated[:, :-1].any() and truncated[:, :-1].any()
    assert (terminated[:, -1] | truncated[:, -1])[:-1].any()
    assert (~valid).any() if mode == "next_step" else valid.all()
    # The truncated final observation is not the reset observation, and V tells them apart.
    reset_offset = 2 if mode == "next_step" else 1
    pairs = truncation_final_and_reset_obs(arrays, reset_offset)
    assert pairs
    for final_obs, reset_obs in pairs:
        assert abs(value_np(final_obs) - value_np(reset_obs)) > 0.05
    # The action matters: the model's prediction moves by more than the tolerance when it
    # does not get the action, and every action component varies.
    actions = np.concatenate([a["actions"].reshape(-1, ACTION_DIM) for a in arrays])
    assert (actions.std(axis=0) > 0.3).all()
    obs = np.concatenate([a["obs"].reshape(-1, 2) for a in arrays])
    assert np.abs(model_np(obs, actions)[0] - model_np(obs, 0 * actions)[0]).max() > 0.1
    # Clipping is active for some samples and inactive for others.
    clipped = unclipped = False
    for rec, result in zip(records, results, strict=True):
        ref = reference(rec)
        over = np.abs(ref["discrepancies"] - ref["discrepancy_median"]) > np.abs(ref["td_errors"])
        clipped |= bool(over[ref["valid"]].any())
        unclipped |= bool((~over)[ref["valid"]].any())
        assert np.abs(result["bonuses"]).max() > 1e-3
    assert clipped and unclipped


def test_dense_final_obs_matches_object_final_obs_with_box_actions() -> None:
    """ale-py-style dense ``final_obs`` (junk rows, no mask) gives the object array's numbers."""
    _, dense = run(make_wrapper("same_step_dense"), NUM_ROLLOUTS)
    _, obj = run(make_wrapper("same_step_object"), NUM_ROLLOUTS)
    for a, b in zip(dense, obj, strict=True):
        for name in ARRAY_FIELDS:
            np.testing.assert_allclose(a[name], b[name], rtol=1e-5, atol=1e-5, err_msg=name)
            assert np.abs(a[name]).max() < 1e3, name  # no junk row of final_obs was read


@pytest.mark.parametrize("mode", MODES)
def test_an_exact_model_of_the_action_has_zero_model_loss(mode: str) -> None:
    """``model_loss``/``reward_model_loss`` are zero for a model that computes the env's own
    transition from the action vector it is given: the model gets each step's action, in the
    row of that step's observation and true next state."""
    _, results = run(make_wrapper(mode, dynamics_model=ExactBoxModel()), 3)
    for result in results:
        assert result["model_loss"] < 1e-10
        assert result["reward_model_loss"] < 1e-10


# ------------------------------------------------------------- the rollout and the core
def record(
    mode: str,
    target: str,
    monkeypatch: pytest.MonkeyPatch,
    actions_fn: ActionFn = box_actions,
    rollouts: int = 3,
    **kwargs: Any,
) -> tuple[PomeVectorWrapper, list[Record], list[dict[str, Any]], list[tuple[Any, ...]]]:
    """Runs a wrapper with a trainable model; returns it, what the test saw, the infos, and per
    rollout what the wrapper passed to compute_pome (the rollout, the model, the trainer's
    state)."""
    options: dict[str, Any] = {
        "target": target,
        "dynamics_model": None if target == "model_free" else LinearBoxModel(),
        "model_lr": 0.05,
        "model_epochs": 2,
        "model_minibatches": 3,
        "value_batch_size": 4,
    }
    options.update(kwargs)
    wrapper = make_wrapper(mode, **options)
    captured = spy_compute_pome(monkeypatch, wrapper_call_state(wrapper))
    records, infos = run(wrapper, rollouts, actions_fn)
    return wrapper, records, infos, captured


def core_kwargs(model: nn.Module | None, target: str) -> dict[str, Any]:
    return {
        "value_fn": CountingValueFn(),
        "dynamics_model": model,
        "gamma": GAMMA,
        "gae_lambda": GAE_LAMBDA,
        "alpha": ALPHA,
        "target": target,
        "value_batch_size": 4,
    }


@pytest.mark.parametrize("mode", ["same_step_object", "next_step"])
@pytest.mark.parametrize("target", ["pome", "model_based", "model_free"])
def test_compute_pome_on_the_recorded_box_rollout_is_the_wrappers_info(
    mode: str, target: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    wrapper, records, infos, captured = record(mode, target, monkeypatch)
    assert len(captured) == len(infos) == 3
    trainer = None
    for rec, info, (rollout, model, trainer_state) in zip(records, infos, captured, strict=True):
        d = rec.arrays()
        np.testing.assert_array_equal(rollout.obs.numpy(), d["obs"])
        assert rollout.actions.dtype == torch.float32
        assert tuple(rollout.actions.shape) == (NUM_STEPS, NUM_ENVS, ACTION_DIM)
        np.testing.assert_array_equal(rollout.actions.numpy(), d["actions"].astype(np.float32))
        np.testing.assert_array_equal(rollout.next_obs.numpy(), d["next_obs"])
        np.testing.assert_array_equal(rollout.decisions.numpy(), info["valid"])
        # compute_pome on it, with the model as it was, is the wrapper's info.
        result = compute_pome(rollout, **core_kwargs(model, target))
        assert_infos_equal(result.as_info(), info, skip=(*TIMING_KEYS, "model_train_loss"))
        # And the trainer, from its state then, trains to the wrapper's loss.
        if trainer_state is None:
            assert wrapper.trainer is None and np.isnan(info["model_train_loss"])
            continue
        trainer = DynamicsModelTrainer(LinearBoxModel(seed=9), lr=1.0, epochs=2, minibatches=3)
        trainer.load_state_dict(trainer_state)
        assert trainer.fit(rollout) == info["model_train_loss"]
        assert np.isfinite(info["model_train_loss"])
    if wrapper.trainer is not None:
        assert trainer is not None
        for key, value in wrapper.trainer.model.state_dict().items():
            assert torch.equal(trainer.model.state_dict()[key], value), key
    if mode == "next_step":
        assert (~np.stack([info["valid"] for info in infos])).any(), "no invalid step recorded"


@pytest.mark.parametrize("action_dim", [1, 3])
@pytest.mark.parametrize("mode", ["same_step_object", "next_step"])
def test_the_rollout_records_exactly_the_actions_passed_to_step(
    mode: str, action_dim: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The wrapper records the action as passed to ``step()``: as a float32 ``(k, n, d)``
    array (the action space's dtype), not clipped to the space's bounds, not rescaled.

    That action is what the env executes here, and what the dynamics model is fitted to. A
    learner whose policy samples outside the bounds (a Gaussian policy) and whose env
    expects actions inside them passes the clipped action to ``step()``: clipping is the
    learner's job, and the model then learns the transition of the action executed.
    """
    rng = np.random.default_rng(0)

    def wide_actions(step: int, num_envs: int) -> np.ndarray:  # float64, outside [-1, 1] too
        return rng.uniform(-1.5, 1.5, (num_envs, action_dim))

    wrapper, records, _, captured = record(
        mode,
        "model_free",
        monkeypatch,
        actions_fn=wide_actions,
        rollouts=2,
        env=box_env(mode, action_dim=action_dim),
    )
    assert wrapper.single_action_space == spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
    for rec, (rollout, _, _) in zip(records, captured, strict=True):
        passed = np.stack(rec.actions)
        assert passed.dtype == np.float64 and (np.abs(passed) > 1.0).any()
        assert rollout.actions.dtype == torch.float32
        assert tuple(rollout.actions.shape) == (NUM_STEPS, NUM_ENVS, action_dim)
        np.testing.assert_array_equal(rollout.actions.numpy(), passed.astype(np.float32))


# ---------------------------------------------------------------- the default Box model
TRAIN_ENVS = 8
TRAIN_STEPS = 32
TRAIN_SCHEDULES = alternating([6 + i for i in range(TRAIN_ENVS)])
FITS = 6




def random_box_actions(seed: int) -> ActionFn:
    """Uniform action vectors in ``[-1, 1]^d`` from a generator seeded once."""
    rng = np.random.default_rng(seed)
    return lambda step, num_envs: rng.uniform(-1.0, 1.0, (num_envs, ACTION_DIM))


def held_out_error(model: nn.Module, rollout: Rollout) -> float:
    """The model's mean ``L_T`` on the rollout's valid transitions (:func:`compute_pome`'s)."""
    kwargs = core_kwargs(model, "pome") | {"value_batch_size": 1024}
    return compute_pome(rollout, **kwargs).model_loss


def action_blind_error(rollout: Rollout) -> float:
    """The smallest mean ``L_T`` of any affine predictor of ``s_{t+1}`` from ``s_t`` alone,
    least-squares fitted on the rollout's valid transitions themselves (closed form): the
    share of the next state that only the action explains."""
    valid = rollout.decisions.numpy().reshape(-1)
    obs = rollout.obs.numpy().reshape(-1, 2)[valid].astype(np.float64)
    nxt = rollout.next_obs.numpy().reshape(-1, 2)[valid].astype(np.float64)
    design = np.concatenate([obs, np.ones((len(obs), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(design, nxt, rcond=None)
    return float(((design @ coef - nxt) ** 2).sum(1).mean())


@pytest.mark.usefixtures("one_thread")
def test_the_wrappers_default_box_model_learns_the_dynamics(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The wrapper's default model for a ``Box`` action (``build_dynamics_model``: a
    :class:`VectorDynamicsModel` fed the raw action vector), trained by the wrapper's
    :class:`DynamicsModelTrainer` on Box-action rollouts (``NEXT_STEP``, so with reset steps
    it must leave out). Each rollout's ``model_loss`` is that of the model before it saw the
    rollout (held out); after a few fits it is well below what any predictor blind to the
    action reaches on that rollout, even fitted to it."""
    env = ToyVectorEnv.affine_box("next_step", TRAIN_SCHEDULES, action_dim=ACTION_DIM)
    wrapper, _, infos, captured = record(
        "next_step",
        "pome",
        monkeypatch,
        actions_fn=random_box_actions(1),
        rollouts=FITS + 1,
        env=env,
        dynamics_model=None,
        num_steps=TRAIN_STEPS,
        model_lr=1e-2,
        model_epochs=4,
        model_minibatches=4,
        value_batch_size=1024,
    )
    model = wrapper.dynamics_model
    assert isinstance(model, VectorDynamicsModel)
    assert not model.discrete_actions and model.action_dim == ACTION_DIM
    assert all(np.isfinite(info["model_train_loss"]) for info in infos)
    last = captured[-1][0]
    assert (~last.valid).any()
    blind = action_blind_error(last)
    assert blind > 0.02  # the action explains a real share of the next state
    losses = [info["model_loss"] for info in infos]
    assert losses[-1] < 0.2 * losses[0], losses
    assert losses[-1] < 0.25 * blind, (losses, blind)


@pytest.mark.usefixtures("one_thread")
def test_the_trainer_fits_the_default_box_model(monkeypatch: pytest.MonkeyPatch) -> None:
    """:class:`DynamicsModelTrainer` on its own with ``build_dynamics_model(obs_space,
    box_action_space)``, on recorded Box-action rollouts (``SAME_STEP``, final observations
    as the true next states): the ``L_T`` on a rollout it never trains on falls after a few
    fits, to well below the action-blind least-squares error of that rollout."""
    env = ToyVectorEnv.affine_box("same_step_object", TRAIN_SCHEDULES, action_dim=ACTION_DIM)
    _, _, _, captured = record(
        "same_step_object",
        "model_free",
        monkeypatch,
        actions_fn=random_box_actions(3),
        rollouts=FITS + 1,
        env=env,
        num_steps=TRAIN_STEPS,
        value_batch_size=1024,
    )
    *train, held_out = (c[0] for c in captured)
    assert held_out.truncated.any() and held_out.terminated.any()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = build_dynamics_model(env.single_observation_space, env.single_action_space)
    assert isinstance(model, VectorDynamicsModel) and not model.discrete_actions
    trainer = DynamicsModelTrainer(model, lr=1e-2, epochs=4, minibatches=4, seed=0)
    before = held_out_error(model, held_out)
    train_losses = [trainer.fit(rollout) for rollout in train]
    after = held_out_error(model, held_out)
    blind = action_blind_error(held_out)
    assert np.isfinite(train_losses).all()
    assert after < 0.2 * before, (before, after)
    assert after < 0.25 * blind, (after, blind)
