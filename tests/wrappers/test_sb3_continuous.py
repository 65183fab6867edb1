"""wrappers.sb3.PomeCallback on Box-action envs under VecNormalize (rl-zoo3's MuJoCo setting).

``VecNormalize(norm_obs=True, norm_reward=True)`` hands SB3 normalised observations (the
``terminal_observation`` of an episode's end included) and rewards scaled by a running
return std, and updates both statistics at every step. The callback must use exactly what
SB3 stored: ``target="model_free"`` reproduces SB3's own advantages and returns on Pendulum
and on HalfCheetah with truncations inside the rollouts; with ``target="pome"`` the dynamics
model sees the normalised observations SB3 stores, the normalised terminal observation at a
truncation, and the clipped action the env executed.
"""

from __future__ import annotations

import itertools
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from wrappers.models import VectorDynamicsModel
from wrappers.sb3 import PomeCallback

Stats = tuple[np.ndarray, np.ndarray]


# Small SB3 nets are fastest on one thread (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread", "sb3_logs_in_tmp_path")


class RawFinals(VecEnvWrapper):
    """Below VecNormalize: keeps a copy of each raw terminal observation in the info, before
    VecNormalize replaces ``terminal_observation`` with its normalised version."""

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        for i in np.flatnonzero(dones):
            infos[i]["raw_terminal_observation"] = np.array(infos[i]["terminal_observation"])
        return obs, rewards, dones, infos


class Record(BaseCallback):
    """Per step: VecNormalize's observation statistics after the step, the raw and the
    normalised new observations and rewards, the sampled and the executed actions, the
    episode ends with their (raw and normalised) terminal observations. Per rollout: the
    statistics at its start and copies of the buffer at its end."""

    def __init__(self) -> None:
        super().__init__()
        self.rollouts: list[dict[str, Any]] = []

    def _vec_normalize(self) -> VecNormalize:
        normalize = self.model.get_vec_normalize_env()
        assert normalize is not None
        return normalize

    def _stats(self) -> Stats | None:
        normalize = self._vec_normalize()
        if not normalize.norm_obs:
            return None
        return normalize.obs_rms.mean.copy(), normalize.obs_rms.var.copy()

    def _on_rollout_start(self) -> None:
        self.rollouts.append({"stats": [self._stats()], "steps": []})

    def _on_step(self) -> bool:
        loc, normalize = self.locals, self._vec_normalize()
        ends = {}
        for i in np.flatnonzero(loc["dones"]):
            info = loc["infos"][i]
            ends[int(i)] = (
                bool(info.get("TimeLimit.truncated", False)),
                np.array(info["terminal_observation"]),
                info.get("raw_terminal_observation"),
            )
        self.rollouts[-1]["stats"].append(self._stats())
        self.rollouts[-1]["steps"].append(
            {
                "new_obs": np.array(loc["new_obs"]),
                "raw_obs": np.array(normalize.get_original_obs()),
                "rewards": np.array(loc["rewards"]),
                "raw_rewards": np.array(normalize.get_original_reward()),
                "actions": np.array(loc["actions"]),
                "clipped_actions": np.array(loc["clipped_actions"]),
                "ends": ends,
            }
        )
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        names = ("observations", "actions", "rewards", "values", "advantages", "returns")
        self.rollouts[-1].update({name: getattr(buffer, name).copy() for name in names})
        values = self.model.logger.name_to_value
        self.rollouts[-1]["logged"] = {k: v for k, v in values.items() if k.startswith("pome/")}

    @property
    def truncations_inside(self) -> int:
        """Truncations at a step that is not a rollout's last."""
        return sum(
            truncated
            for rollout in self.rollouts
            for step in rollout["steps"][:-1]
            for truncated, _, _ in step["ends"].values()
        )


def normalised_env(
    env_id: str, max_episode_steps: int, n_envs: int = 2, **kwargs: Any
) -> VecNormalize:
    venv = make_vec_env(
        env_id, n_envs=n_envs, seed=0, env_kwargs={"max_episode_steps": max_episode_steps}
    )
    return VecNormalize(RawFinals(venv), **{"norm_obs": True, "norm_reward": True, **kwargs})


def small_ppo(env: VecEnv, n_steps: int = 64, **kwargs: Any) -> PPO:
    return PPO("MlpPolicy", env, n_steps=n_steps, batch_size=64, n_epochs=1, seed=1, **kwargs)


def learn(model: PPO, pome: PomeCallback, timesteps: int) -> tuple[Record, Record]:
    """``learn`` with a Record before (SB3's numbers) and one after the callback."""
    before, after = Record(), Record()
    model.learn(timesteps, callback=CallbackList([before, pome, after]))
    return before, after


def assert_matches_sb3(before: Record, after: Record) -> None:
    assert len(before.rollouts) == len(after.rollouts) > 0
    for sb3, pome in zip(before.rollouts, after.rollouts, strict=True):
        np.testing.assert_allclose(pome["advantages"], sb3["advantages"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(pome["returns"], sb3["returns"], rtol=1e-5, atol=1e-5)


def normalise(obs: np.ndarray, stats: Stats, normalize: VecNormalize) -> np.ndarray:
    """VecNormalize's formula with the given statistics."""
    mean, var = stats
    scaled = (obs - mean) / np.sqrt(var + normalize.epsilon)
    return np.clip(scaled, -normalize.clip_obs, normalize.clip_obs).astype(np.float32)


# ------------------------------------------------------------ model_free reproduces SB3
def test_model_free_reproduces_sb3_on_pendulum_with_vecnormalize_and_truncations() -> None:
    env = normalised_env("Pendulum-v1", max_episode_steps=50)
    model = small_ppo(env)
    pome = PomeCallback(target="model_free")
    before, after = learn(model, pome, 3 * 128)
    assert before.truncations_inside >= 4  # steps 49, 99 and 149 of both envs
    assert_matches_sb3(before, after)
    assert pome.dynamics_model is None and pome.rollouts == 3

    # The rewards the callback kept are the normalised ones SB3 trains on, before SB3 folds
    # γ·V(final obs) into the truncated ones.
    rollout, steps = pome.last_rollout, before.rollouts[-1]["steps"]
    assert rollout is not None
    rewards = np.stack([step["rewards"] for step in steps])
    raw_rewards = np.stack([step["raw_rewards"] for step in steps])
    np.testing.assert_array_equal(rollout.rewards.numpy(), rewards)
    assert not np.allclose(rewards, raw_rewards)
    truncated = rollout.truncated.numpy()
    assert truncated.any() and not rollout.terminated.numpy().any()
    buffer_rewards = before.rollouts[-1]["rewards"]
    np.testing.assert_array_equal(buffer_rewards[~truncated], rewards[~truncated])
    assert (buffer_rewards[truncated] != rewards[truncated]).all()


def test_model_free_reproduces_sb3_on_halfcheetah_with_vecnormalize_and_truncations() -> None:
    env = normalised_env("HalfCheetah-v4", max_episode_steps=40)
    model = small_ppo(env)
    pome = PomeCallback(target="model_free")
    before, after = learn(model, pome, 2 * 128)
    assert before.truncations_inside >= 6  # steps 39, 79 and 119 of both envs
    assert_matches_sb3(before, after)
    rollout = pome.last_rollout
    assert rollout is not None and rollout.obs.shape == (64, 2, 17)
    np.testing.assert_array_equal(rollout.obs.numpy(), before.rollouts[-1]["observations"])


# ------------------------------------------------------------------------------- POME
def test_pome_on_halfcheetah_with_vecnormalize_sees_what_sb3_stores() -> None:
    env = normalised_env("HalfCheetah-v4", max_episode_steps=40)
    model = small_ppo(env)
    pome = PomeCallback(alpha=0.5, model_lr=1e-3, seed=0)
    _, after = learn(model, pome, 2 * 128)
    assert isinstance(pome.dynamics_model, VectorDynamicsModel)
    normalize = model.get_vec_normalize_env()
    assert normalize is not None
    recorded = after.rollouts[-1]
    steps = recorded["steps"]
    rollout, result = pome.last_rollout, pome.last_result
    assert rollout is not None and result is not None

    # s_t: the normalised observations SB3 stored in its buffer, exactly.
    obs = rollout.obs.numpy()
    np.testing.assert_array_equal(obs, recorded["observations"])
    raw = np.stack([step["raw_obs"] for step in steps])
    assert not np.allclose(obs[1:], raw[:-1])
    assert np.abs(obs).max() <= normalize.clip_obs

    # s_{t+1}: new_obs, and at an episode's end the normalised terminal observation (the
    # raw final observation under the statistics of that step), not the reset observation.
    next_obs = rollout.next_obs.numpy()
    truncations = 0
    for t, step in enumerate(steps):
        for i in range(2):
            if i not in step["ends"]:
                np.testing.assert_array_equal(next_obs[t, i], step["new_obs"][i])
                continue
            truncated, final, raw_final = step["ends"][i]
            assert truncated and rollout.truncated[t, i]
            truncations += 1
            np.testing.assert_array_equal(next_obs[t, i], final)
            expected = normalise(raw_final, recorded["stats"][t + 1], normalize)
            np.testing.assert_allclose(next_obs[t, i], expected, rtol=1e-6, atol=1e-6)
            assert not np.allclose(next_obs[t, i], step["new_obs"][i])
    # Steps 79 and 119 of both envs: t = 15 and 55 of the second rollout.
    assert truncations == int(rollout.truncated.sum()) == 4

    # a_t: the executed, clipped action; SB3's buffer keeps the unclipped sample.
    low, high = model.action_space.low, model.action_space.high
    actions = rollout.actions.numpy()
    np.testing.assert_array_equal(actions, np.stack([s["clipped_actions"] for s in steps]))
    np.testing.assert_array_equal(actions, np.clip(recorded["actions"], low, high))
    assert (np.abs(recorded["actions"]) > high).any()
    assert ((actions >= low) & (actions <= high)).all()

    # r_t: the normalised reward.
    np.testing.assert_array_equal(rollout.rewards.numpy(), np.stack([s["rewards"] for s in steps]))

    # The bonus is finite and non-zero, and the buffer holds POME's numbers.
    bonuses = result.bonuses.numpy()
    assert np.isfinite(bonuses).all() and np.abs(bonuses).sum() > 0
    assert np.isfinite(result.model_loss) and np.isfinite(result.model_train_loss)
    np.testing.assert_array_equal(recorded["advantages"], result.advantages.numpy())
    np.testing.assert_allclose(
        recorded["returns"], recorded["advantages"] + recorded["values"], rtol=1e-6
    )


# --------------------------------------------------------- statistics moving in a rollout
def test_recorded_observations_are_sb3s_while_the_statistics_move() -> None:
    env = normalised_env("Pendulum-v1", max_episode_steps=50)
    model = small_ppo(env)
    pome = PomeCallback(alpha=0.1, seed=0)
    _, after = learn(model, pome, 2 * 128)
    normalize = model.get_vec_normalize_env()
    assert normalize is not None
    recorded = after.rollouts[-1]
    stats, steps = recorded["stats"], recorded["steps"]
    rollout = pome.last_rollout
    assert rollout is not None
    (mean0, var0), (mean1, var1) = stats[0], stats[-1]
    # VecNormalize updated its statistics at every step of the rollout ...
    assert all(not np.array_equal(a[0], b[0]) for a, b in itertools.pairwise(stats))
    # ... and the callback kept each observation as SB3 normalised and stored it at its step.
    buffer_obs = recorded["observations"]
    np.testing.assert_array_equal(rollout.obs.numpy(), buffer_obs)
    for t in range(1, len(steps)):
        raw = steps[t - 1]["raw_obs"]
        np.testing.assert_allclose(
            buffer_obs[t], normalise(raw, stats[t], normalize), rtol=1e-6, atol=1e-6
        )
    # Under the rollout's final statistics the early observations would read differently.
    raw_first = steps[0]["raw_obs"]
    drift = np.abs(normalise(raw_first, stats[-1], normalize) - buffer_obs[1]).max()
    assert drift > 1e-3

    # The drift, logged in units of the starting std.
    std0, std1 = np.sqrt(var0 + normalize.epsilon), np.sqrt(var1 + normalize.epsilon)
    expected = {
        "mean_shift": float(np.max(np.abs(mean1 - mean0) / std0)),
        "std_change": float(np.max(np.abs(std1 / std0 - 1.0))),
    }
    assert pome.last_obs_norm_drift == pytest.approx(expected)
    assert expected["mean_shift"] > 0 and expected["std_change"] > 0
    assert recorded["logged"]["pome/obs_norm_mean_shift"] == pytest.approx(expected["mean_shift"])
    assert recorded["logged"]["pome/obs_norm_std_change"] == pytest.approx(expected["std_change"])

    # Frozen statistics (VecNormalize.training = False): no drift, and still SB3's obs.
    normalize.training = False
    _, frozen = learn(model, pome, 128)
    assert pome.last_obs_norm_drift == {"mean_shift": 0.0, "std_change": 0.0}
    np.testing.assert_array_equal(
        pome.last_rollout.obs.numpy(), frozen.rollouts[-1]["observations"]
    )


def test_no_observation_drift_is_logged_without_normalised_observations() -> None:
    env = normalised_env("Pendulum-v1", max_episode_steps=50, norm_obs=False)
    pome = PomeCallback(target="model_free")
    _, after = learn(small_ppo(env), pome, 128)
    assert pome.last_obs_norm_drift is None
    logged = after.rollouts[-1]["logged"]
    assert "pome/obs_norm_mean_shift" not in logged and "pome/obs_norm_std_change" not in logged


# -------------------------------------------------------------------- still refused
class FrameEnv(gym.Env):
    """uint8 frames with a Discrete action; VecNormalize(norm_obs=True) makes them float32."""

    observation_space = gym.spaces.Box(0, 255, (4, 16, 16), np.uint8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> Any:
        return self.observation_space.sample(), 0.0, False, False, {}


class DictEnv(FrameEnv):
    observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1.0, 1.0, (3,), np.float32)})

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> Any:
        return self.observation_space.sample(), 0.0, False, False, {}


def test_what_still_cannot_work_is_refused_in_one_line() -> None:
    # Normalised frames are float32: the default frame model takes uint8 frames.
    env = VecNormalize(make_vec_env(FrameEnv, n_envs=1))
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=16, n_epochs=1)
    with pytest.raises(ValueError, match="dynamics_model") as excinfo:
        model.learn(16, callback=PomeCallback())
    message = str(excinfo.value)
    assert "\n" not in message and message.startswith("PomeCallback: ")
    model.learn(16, callback=PomeCallback(target="model_free"))  # needs no model

    env = VecNormalize(make_vec_env(DictEnv, n_envs=1))
    model = PPO("MultiInputPolicy", env, n_steps=16, batch_size=16, n_epochs=1)
    with pytest.raises(TypeError, match="RolloutBuffer") as excinfo:
        model.learn(16, callback=PomeCallback())
    assert "\n" not in str(excinfo.value)
