"""Every field of ``info["pome"]`` against an independent float64 reference of the paper.

The reference below is written from the equations of Pan et al. (AAAI 2019) in plain numpy and
never calls :mod:`wrappers.pome_math`:

* ``Q_f = r_t + γ(1 − terminated_t) V(s_{t+1})`` with ``s_{t+1}`` the TRUE next state,
* ``Q_b = r̂(s_t, a_t) + γ(1 − terminated_t) V(T̂(s_t, a_t))``,
* ``δ_t = Q_f − V(s_t)``, ``ε_t = |Q_b − Q_f|``, ``ε̄ = median(ε)`` over the valid samples,
* ``bonus_t = α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)``, ``δ^POME_t = δ_t + bonus_t``,
* ``Â_t = Σ_j (γλ)^j δ^POME_{t+j}`` within an episode (a forward double loop), and
  ``returns = Â_t + V(s_t)``.

The environment is a tiny deterministic vector env whose episodes terminate and truncate at
different steps in different envs, in all three autoreset flavours the wrapper supports.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from tests.paper_reference import ARRAY_FIELDS, SCALAR_FIELDS, paper_quantities
from tests.toy_envs import JUNK, MODES, Schedule, ToyVectorEnv
from tests.wrappers.recording import (
    Record,
    RolloutRecorder,
    record_rollouts,
    truncation_final_and_reset_obs,
)
from wrappers import PomeVectorWrapper

GAMMA = 0.9
GAE_LAMBDA = 0.8
ALPHA = 0.5
NUM_STEPS = 5
NUM_ROLLOUTS = 5
NUM_ENVS = 3

# Per env: a cycle of episodes, each (length in transitions, how it ends).
SCHEDULES: tuple[Schedule, ...] = (
    ((3, "terminated"), (5, "truncated"), (2, "terminated")),
    ((4, "truncated"), (6, "terminated"), (1, "truncated")),
    ((7, "terminated"), (2, "truncated")),
)


# --------------------------------------------------------------------------- environment
def toy_env(mode: str, schedules: tuple[Schedule, ...] = SCHEDULES) -> ToyVectorEnv:
    """The affine toy env (:meth:`ToyVectorEnv.affine`) with ``elapsed`` in its step info; in
    ``"same_step_dense"`` its ``final_obs`` comes without a ``_final_obs`` mask."""
    return ToyVectorEnv.affine(mode, schedules, final_obs_mask=False, report_elapsed=True)


def toy_actions(step: int, num_envs: int) -> np.ndarray:
    """A fixed, varied action sequence."""
    return np.array([(7 * step + 3 * i + step // 2) % 3 for i in range(num_envs)], np.int64)


# ------------------------------------------------------------------- known V, r̂ and T̂
W = np.array([0.7, -1.3])
B = 0.25


def value_np(obs: np.ndarray) -> np.ndarray:
    """``V(s) = w·s + b + 0.2 tanh(s_0 s_1)`` in float64."""
    obs = np.asarray(obs, dtype=np.float64)
    return obs @ W + B + 0.2 * np.tanh(obs[..., 0] * obs[..., 1])


class CountingValueFn:
    """The same ``V`` in torch; counts the observations it is asked about."""

    def __init__(self) -> None:
        self.seen = 0

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        self.seen += obs.shape[0]
        obs64 = obs.double()
        w = torch.tensor(W, dtype=torch.float64)
        v = obs64 @ w + B + 0.2 * torch.tanh(obs64[:, 0] * obs64[:, 1])
        return v.float()


def model_np(obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``T̂(s, a) = 0.5 s + a`` and ``r̂(s, a) = 0.1 Σ s − a`` in float64."""
    obs = np.asarray(obs, dtype=np.float64)
    a = np.asarray(actions, dtype=np.float64)
    return obs * 0.5 + a[..., None], obs.sum(-1) * 0.1 - a


class FixedDynamics(nn.Module):
    """The same hand-set ``(T̂, r̂)`` as a torch module with no trainable parameters."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("scale", torch.tensor(0.5))

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        a = actions.to(obs.dtype)
        return obs * self.scale + a[:, None], obs.sum(-1) * 0.1 - a


# ------------------------------------------------------------------------ the rollouts
def make_wrapper(
    mode: str, value_fn: CountingValueFn | None = None, **kwargs: Any
) -> PomeVectorWrapper:
    options: dict[str, Any] = {
        "num_steps": NUM_STEPS,
        "gamma": GAMMA,
        "gae_lambda": GAE_LAMBDA,
        "alpha": ALPHA,
        "dynamics_model": FixedDynamics(),
        "model_epochs": 0,
        "seed": 0,
    }
    options.update(kwargs)
    return PomeVectorWrapper(toy_env(mode), value_fn or CountingValueFn(), **options)


def run(
    wrapper: PomeVectorWrapper,
    num_rollouts: int,
    provide: Any = None,
) -> tuple[list[Record], list[dict[str, Any]], list[dict[str, Any]]]:
    """Runs ``num_rollouts`` rollouts of :func:`toy_actions`; returns the test's records, the
    ``info["pome"]`` dicts and every step's info. ``provide(obs)``, if given, is handed to
    ``provide_values`` each step."""
    return record_rollouts(wrapper, num_rollouts, toy_actions, provide)


# ------------------------------------------------------------------------- the reference
def reference(
    rec: Record, gamma: float = GAMMA, gae_lambda: float = GAE_LAMBDA, alpha: float = ALPHA
) -> dict[str, Any]:
    """The paper's quantities for one rollout, in float64, straight from the equations."""
    return paper_quantities(
        rec.arrays(), value_np, model_np, gamma=gamma, gae_lambda=gae_lambda, alpha=alpha
    )


def assert_matches_reference(result: dict[str, Any], ref: dict[str, Any]) -> None:
    valid = ref["valid"]
    np.testing.assert_array_equal(result["valid"], valid)
    assert result["valid"].dtype == np.bool_
    for name in ARRAY_FIELDS:
        got = result[name]
        assert got.dtype == np.float32, name
        assert got.shape == (NUM_STEPS, NUM_ENVS), name
        assert np.isfinite(got).all(), name
        np.testing.assert_allclose(got[valid], ref[name][valid], rtol=1e-5, atol=1e-5, err_msg=name)
    invalid = ~valid
    # An invalid sample (the reset step of NEXT_STEP) carries no advantage and no bonus, and
    # its return is its value.
    np.testing.assert_array_equal(result["advantages"][invalid], 0.0)
    np.testing.assert_array_equal(result["pome_td_errors"][invalid], 0.0)
    np.testing.assert_array_equal(result["bonuses"][invalid], 0.0)
    np.testing.assert_allclose(result["values"], ref["values"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(result["returns"][invalid], ref["values"][invalid], atol=1e-5)
    for name in ("alpha", *SCALAR_FIELDS):
        assert isinstance(result[name], float), name
        np.testing.assert_allclose(result[name], ref[name], rtol=1e-5, atol=1e-5, err_msg=name)
    assert np.isnan(result["model_train_loss"])  # frozen model: no training


# ------------------------------------------------------------------------------ tests
@pytest.mark.parametrize("mode", MODES)
def test_every_field_matches_the_paper(mode: str) -> None:
    wrapper = make_wrapper(mode)
    records, results, _ = run(wrapper, NUM_ROLLOUTS)
    for rec, result in zip(records, results, strict=True):
        assert_matches_reference(result, reference(rec))
    wrapper.close()


@pytest.mark.parametrize("mode", MODES)
def test_the_scenario_covers_every_case(mode: str) -> None:
    """The rollouts hold what the reference test is meant to exercise."""
    records, results, _ = run(make_wrapper(mode), NUM_ROLLOUTS)
    arrays = [rec.arrays() for rec in records]
    terminated = np.stack([a["terminated"] for a in arrays])  # (rollouts, k, n)
    truncated = np.stack([a["truncated"] for a in arrays])
    valid = np.stack([a["valid"] for a in arrays])
    # Episodes terminate and truncate inside rollouts, at different steps in different envs.
    assert terminated[:, :-1].any() and truncated[:, :-1].any()
    assert len({tuple(np.flatnonzero(terminated[..., i].ravel())) for i in range(3)}) == 3
    # Some episode ends on the last step of a rollout, so state crosses the boundary.
    assert (terminated[:, -1] | truncated[:, -1])[:-1].any()
    if mode == "next_step":
        assert (~valid).any()
        assert (~valid[1:, 0]).any()  # step 0 of a later rollout is the reset step
    else:
        assert valid.all()
    # The truncated final observation is not the reset observation, and V tells them apart.
    reset_offset = 2 if mode == "next_step" else 1  # where the reset observation shows
    pairs = truncation_final_and_reset_obs(arrays, reset_offset)
    assert pairs
    for final_obs, reset_obs in pairs:
        assert abs(value_np(final_obs) - value_np(reset_obs)) > 0.05
    # Clipping is active for some samples and inactive for others.
    clipped = unclipped = False
    for rec, result in zip(records, results, strict=True):
        ref = reference(rec)
        centred = ref["discrepancies"] - ref["discrepancy_median"]
        over = np.abs(centred) > np.abs(ref["td_errors"])
        clipped |= bool(over[ref["valid"]].any())
        unclipped |= bool((~over)[ref["valid"]].any())
        assert np.abs(result["bonuses"]).max() > 1e-3
    assert clipped and unclipped


def test_dense_final_obs_junk_rows_are_ignored() -> None:
    """With ale-py-style dense ``final_obs`` the wrapper reads only the rows of ended envs."""
    _, results_dense, infos = run(make_wrapper("same_step_dense"), NUM_ROLLOUTS)
    _, results_object, _ = run(make_wrapper("same_step_object"), NUM_ROLLOUTS)
    assert any("final_obs" in info and (info["final_obs"] == JUNK).any() for info in infos)
    for dense, obj in zip(results_dense, results_object, strict=True):
        for name in ARRAY_FIELDS:
            np.testing.assert_allclose(dense[name], obj[name], rtol=1e-5, atol=1e-5)
            assert np.abs(dense[name]).max() < 1e3


@pytest.mark.parametrize("mode", MODES)
def test_info_key_only_on_the_last_step_of_a_rollout(mode: str) -> None:
    wrapper = make_wrapper(mode)
    _, _, infos = run(wrapper, 3)
    for step, info in enumerate(infos):
        if (step + 1) % NUM_STEPS == 0:
            assert isinstance(info["pome"], dict)
            mask = info["_pome"]
            assert mask.dtype == np.bool_ and mask.shape == (NUM_ENVS,) and mask.all()
            assert set(ARRAY_FIELDS) | {"valid"} <= set(info["pome"])
        else:
            assert "pome" not in info and "_pome" not in info
        assert "elapsed" in info  # the env's own info passes through
    assert wrapper.rollout_step == 0


@pytest.mark.parametrize("mode", MODES)
def test_rollout_step_counts_within_a_rollout(mode: str) -> None:
    wrapper = make_wrapper(mode)
    wrapper.reset()
    for t in range(1, 2 * NUM_STEPS + 1):
        wrapper.step(toy_actions(t, NUM_ENVS))
        assert wrapper.rollout_step == t % NUM_STEPS


def test_next_step_done_on_last_step_invalidates_step_zero_of_next_rollout() -> None:
    # Env 0 ends an episode on every 5th transition: t = 4 of rollout 0 is its end, so
    # t = 0 of rollout 1 is the reset step.
    schedules = (((5, "terminated"),), ((50, "truncated"),))
    env = toy_env("next_step", schedules)
    wrapper = PomeVectorWrapper(
        env,
        CountingValueFn(),
        num_steps=NUM_STEPS,
        gamma=GAMMA,
        gae_lambda=GAE_LAMBDA,
        alpha=ALPHA,
        dynamics_model=FixedDynamics(),
        model_epochs=0,
    )
    wrapper.reset()
    results, rewards = [], []
    for step in range(2 * NUM_STEPS):
        _, reward, terminated, _, info = wrapper.step(toy_actions(step, 2))
        rewards.append(reward)
        assert terminated[0] == (step == NUM_STEPS - 1)
        if "pome" in info:
            results.append(info["pome"])
    first, second = results
    assert first["valid"].all()
    assert not second["valid"][0, 0] and second["valid"][1:, 0].all()
    assert second["valid"][:, 1].all()
    assert second["advantages"][0, 0] == 0.0
    assert second["returns"][0, 0] == second["values"][0, 0]
    # The terminal step of rollout 0 has no bootstrap (Q_f = r) and its advantage is δ alone.
    assert rewards[NUM_STEPS - 1][0] != 0.0
    np.testing.assert_allclose(first["model_free_targets"][-1, 0], rewards[NUM_STEPS - 1][0])
    np.testing.assert_allclose(first["advantages"][-1, 0], first["pome_td_errors"][-1, 0])


def test_model_losses_use_the_true_next_state() -> None:
    """``model_loss``/``reward_model_loss`` are zero for a model that knows the env exactly."""

    class ExactModel(nn.Module):
        def forward(
            self, obs: torch.Tensor, actions: torch.Tensor
        ) -> tuple[torch.Tensor, torch.Tensor]:
            a = actions.to(torch.float64)
            s = obs.to(torch.float64)
            i = torch.arange(obs.shape[0]) % NUM_ENVS  # batches are (t, env) row-major
            nxt = torch.stack(
                [0.8 * s[:, 0] + 0.1 * (a + 1.0) + 0.02 * i, 0.9 * s[:, 1] - 0.15 * a + 0.3], 1
            )
            reward = s[:, 0] - 0.5 * s[:, 1] + 0.25 * a + 0.1 * i
            return nxt.float(), reward.float()

    for mode in MODES:
        wrapper = make_wrapper(mode, dynamics_model=ExactModel())
        _, results, _ = run(wrapper, 3)
        for result in results:
            assert result["model_loss"] < 1e-10
            assert result["reward_model_loss"] < 1e-10


@pytest.mark.parametrize("mode", MODES)
def test_provide_values_matches_computed_values(mode: str) -> None:
    plain_fn, provided_fn = CountingValueFn(), CountingValueFn()
    _, plain, _ = run(make_wrapper(mode, plain_fn), 3)

    def provide(obs: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(value_np(obs)).float()

    _, provided, _ = run(make_wrapper(mode, provided_fn), 3, provide=provide)
    for a, b in zip(plain, provided, strict=True):
        for name in (*ARRAY_FIELDS, "discrepancy_median", "model_loss", "reward_model_loss"):
            np.testing.assert_allclose(a[name], b[name], rtol=1e-5, atol=1e-5, err_msg=name)
        np.testing.assert_array_equal(a["valid"], b["valid"])
    # The wrapper skipped V(s_t) for the k·n provided observations of each rollout.
    assert plain_fn.seen - provided_fn.seen == 3 * NUM_STEPS * NUM_ENVS


def test_provided_values_are_the_ones_used() -> None:
    """The numbers handed over replace ``value_fn``'s, also as numpy arrays."""
    _, results, _ = run(
        make_wrapper("same_step_object"), 2, provide=lambda obs: value_np(obs) + 1.0
    )
    records, plain, _ = run(make_wrapper("same_step_object"), 2)
    for rec, result, base in zip(records, results, plain, strict=True):
        ref = reference(rec)
        np.testing.assert_allclose(result["values"], ref["values"] + 1.0, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(
            result["returns"] - result["advantages"], ref["values"] + 1.0, rtol=1e-5, atol=1e-5
        )
        # On the last step the bootstrap V(s_k) is the wrapper's own: δ drops by exactly 1.
        np.testing.assert_allclose(
            result["td_errors"][-1], base["td_errors"][-1] - 1.0, rtol=1e-5, atol=1e-5
        )


def test_provide_values_rejects_a_wrong_shape() -> None:
    wrapper = make_wrapper("same_step_object")
    wrapper.reset()
    with pytest.raises(ValueError, match="values"):
        wrapper.provide_values(np.zeros(NUM_ENVS + 1))


def test_reset_starts_a_new_rollout() -> None:
    """A reset in the middle of a rollout discards it: the next one is a full, fresh rollout."""
    wrapper = make_wrapper("same_step_object")
    wrapper.reset()
    for step in range(2):
        wrapper.step(toy_actions(step, NUM_ENVS))
    records, results, _ = run(wrapper, 1)  # run() resets first
    assert_matches_reference(results[0], reference(records[0]))


def test_alpha_change_between_rollouts_is_used() -> None:
    wrapper = make_wrapper("same_step_object")
    recorder = RolloutRecorder(wrapper, toy_actions)
    recorder.reset()
    for alpha in (ALPHA, 0.0, 0.3):
        wrapper.alpha = alpha
        rec, infos = recorder.rollout()
        result = infos[-1]["pome"]
        ref = reference(rec, alpha=alpha)
        assert result["alpha"] == alpha
        assert_matches_reference(result, ref)
