"""The PPO example (examples/ppo_with_pome.py) runs, and with its defaults learns CartPole."""

from __future__ import annotations

import re
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from tests.helpers import EXAMPLE_FINAL, ROOT, generous, load_script, run_example

EXAMPLE = ROOT / "examples" / "ppo_with_pome.py"
FINAL = re.compile(EXAMPLE_FINAL, re.MULTILINE)
# CartPole pays +1 per step, and its shortest possible episode is 8 steps (the pole falls
# fastest when pushed the same way every step); episodes are truncated at 500.
MIN_EPISODE, MAX_EPISODE = 8, 500


def test_example_script_runs() -> None:
    match, progress = run_example(
        EXAMPLE,
        FINAL,
        "--total-timesteps", "4096", "--seed", "1", "--print-every", "2",
        timeout=generous(120),
    )
    assert match["target"] == "pome"
    assert int(match["steps"]) == 4096
    # 8 iterations of 4 envs x 128 steps, a progress line every 2nd.
    assert [int(m["steps"]) for m in progress] == [1024, 2048, 3072, 4096]
    episodes = [int(m["episodes"]) for m in progress]
    assert episodes == sorted(episodes) and episodes[-1] == int(match["episodes"])
    # The finished games fill the 4096 steps but for at most one unfinished game per env.
    assert (4096 - 4 * MAX_EPISODE) / MAX_EPISODE <= episodes[-1] <= 4096 / MIN_EPISODE
    for m in progress:
        assert MIN_EPISODE <= float(m["mean"]) <= MAX_EPISODE, m.group(0)
        assert np.isfinite(float(m["model_loss"])) and float(m["median"]) >= 0, m.group(0)
    assert float(match["mean"]) == float(progress[-1]["mean"])
    # α is annealed linearly over the 8 iterations from 0.1; each line is an even iteration.
    alphas = [float(m["alpha"]) for m in progress]
    assert alphas == pytest.approx([0.1 * (1 - (it - 1) / 8) for it in (2, 4, 6, 8)], abs=6e-4)


def record_rollouts(example: ModuleType, monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """Makes the example's wrapper record every step's done flags and every rollout."""
    record: dict[str, Any] = {"dones": [], "rollouts": [], "wrappers": []}

    class Recording(example.PomeVectorWrapper):  # type: ignore[name-defined, misc]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            record["wrappers"].append(self)

        def step(self, actions: Any) -> Any:
            out = super().step(actions)
            _, reward, terminated, truncated, info = out
            assert np.all(reward == 1.0)
            record["dones"].append(np.logical_or(terminated, truncated))
            if self.info_key in info:
                record["rollouts"].append(info[self.info_key])
            return out

    monkeypatch.setattr(example, "PomeVectorWrapper", Recording)
    return record


def episode_lengths(dones: np.ndarray) -> list[int]:
    """Lengths of the finished episodes of a ``(steps, envs)`` done array, in the order they
    end (by step, then env): what the example's ``episode_returns`` must be on CartPole."""
    started = np.zeros(dones.shape[1], dtype=int)
    lengths = []
    for t, row in enumerate(dones):
        for i in np.flatnonzero(row):
            lengths.append(t + 1 - started[i])
            started[i] = t + 1
    return lengths


def gae(deltas: np.ndarray, dones: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    out = np.zeros_like(deltas, dtype=np.float64)
    carry = np.zeros(deltas.shape[1])
    for t in reversed(range(len(deltas))):
        carry = deltas[t] + gamma * lam * (1.0 - dones[t]) * carry
        out[t] = carry
    return out


@pytest.mark.parametrize("target", ["pome", "model_free", "model_based"])
def test_train_is_importable(target: str, monkeypatch: pytest.MonkeyPatch) -> None:
    example = load_script(EXAMPLE, "ppo_with_pome")
    args = example.parse_args(
        ["--total-timesteps", "1024", "--target", target, "--no-anneal-alpha", "--seed", "3"]
    )
    assert args.target == target and args.anneal_alpha is False
    record = record_rollouts(example, monkeypatch)
    returns = example.train(args)
    assert len(record["wrappers"]) == 1 and record["wrappers"][0].target == target

    # The returns are exactly the lengths of the games the envs finished (CartPole: +1 per
    # step), integers in [8, 500].
    dones = np.array(record["dones"])
    assert dones.shape == (256, 4)
    assert isinstance(returns, list) and returns
    assert returns == [float(n) for n in episode_lengths(dones)]
    assert all(r.is_integer() and MIN_EPISODE <= r <= MAX_EPISODE for r in returns)

    # Two rollouts of 128 steps x 4 envs, each with finite advantages: GAE(γ, λ) over the
    # target's TD errors, cut at episode ends; returns = advantages + values.
    assert len(record["rollouts"]) == 2
    for k, rollout in enumerate(record["rollouts"]):
        adv, values = rollout["advantages"], rollout["values"]
        assert adv.shape == values.shape == rollout["returns"].shape == (128, 4)
        assert adv.dtype == np.float32 and np.isfinite(adv).all() and np.isfinite(values).all()
        assert rollout["valid"].all()  # SAME_STEP autoreset: every step is a transition
        np.testing.assert_allclose(rollout["returns"], adv + values, rtol=1e-6, atol=1e-6)
        deltas = rollout["pome_td_errors"]
        expected = gae(deltas, dones[128 * k: 128 * (k + 1)], args.gamma, args.gae_lambda)
        np.testing.assert_allclose(adv, expected, rtol=1e-4, atol=1e-4)
        td, bonuses = rollout["td_errors"], rollout["bonuses"]
        if target == "model_free":
            assert np.isnan(rollout["discrepancies"]).all() and not bonuses.any()
            np.testing.assert_array_equal(deltas, td)
        elif target == "pome":
            assert rollout["alpha"] == 0.1 and np.isfinite(rollout["discrepancies"]).all()
            assert np.all(np.abs(bonuses) <= 0.1 * np.abs(td) + 1e-6) and bonuses.any()
            np.testing.assert_allclose(deltas, td + bonuses, rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_allclose(
                deltas, rollout["model_based_targets"] - values, rtol=1e-5, atol=1e-5
            )


def test_cli_rejects_unknown_target() -> None:
    example = load_script(EXAMPLE, "ppo_with_pome")
    with pytest.raises(SystemExit):
        example.parse_args(["--target", "gae"])


@pytest.mark.slow
@pytest.mark.parametrize("target", ["pome", "model_free"])
def test_example_learns_cartpole(target: str) -> None:
    # Default hyperparameters, 150k steps (~40 s alone on a 2-core Xeon, ~110 s when the
    # cores are shared). Seeds 1-5 ended at 371-500 with pome and seeds 1-4 at 391-500 with
    # model_free; a random policy gets ~22 and CartPole-v0's "solved" bar is 195.
    match, _ = run_example(
        EXAMPLE,
        FINAL,
        "--target", target, "--seed", "1", "--total-timesteps", "150000",
        timeout=generous(600),
    )
    assert int(match["steps"]) >= 149_000
    assert float(match["mean"]) >= 300.0, match.group(0)
