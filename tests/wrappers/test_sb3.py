"""wrappers.sb3.PomeCallback: POME advantages for an unmodified Stable-Baselines3 PPO.

The central check is ``target="model_free"``: the callback rebuilds the rollout from what it
recorded (raw rewards, true next observations, terminated vs truncated) and must reproduce
SB3's own advantages and returns, captured from the buffer before the callback replaces
them, on CartPole with truncations inside the rollout and on an Atari frame stack.
"""

from __future__ import annotations

import copy
import importlib.util
import subprocess
import sys
from collections import deque
from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import A2C, DQN, PPO, SAC
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from tests.helpers import ROOT, generous
from wrappers.models import FrameDynamicsModel, VectorDynamicsModel
from wrappers.pome_core import compute_pome
from wrappers.sb3 import PomeCallback, make_atari_vec_env

EXAMPLE = ROOT / "examples" / "sb3_pome.py"
POME_KEYS = (
    "pome/bonus_mean",
    "pome/bonus_abs_mean",
    "pome/discrepancy_median",
    "pome/alpha",
    "pome/model_loss",
    "pome/reward_model_loss",
    "pome/bonus_to_td_ratio",
    "pome/clip_share",
    "pome/reward_discrepancy",
    "pome/value_discrepancy",
)


# Small SB3 nets are fastest on one thread (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread", "sb3_logs_in_tmp_path")


class Capture(BaseCallback):
    """Copies the rollout buffer's advantages, returns, rewards and values at rollout end,
    the logger's pome/ values, and counts episode ends."""

    def __init__(self) -> None:
        super().__init__()
        self.advantages: list[np.ndarray] = []
        self.returns: list[np.ndarray] = []
        self.rewards: list[np.ndarray] = []
        self.values: list[np.ndarray] = []
        self.logged: list[dict[str, float]] = []
        self.progress: list[float] = []
        self.truncations = 0
        self.terminations = 0

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
            if done and info.get("TimeLimit.truncated", False):
                self.truncations += 1
            elif done:
                self.terminations += 1
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        self.advantages.append(buffer.advantages.copy())
        self.returns.append(buffer.returns.copy())
        self.rewards.append(buffer.rewards.copy())
        self.values.append(buffer.values.copy())
        values = self.model.logger.name_to_value
        self.logged.append({key: values[key] for key in values if key.startswith("pome/")})
        self.progress.append(1.0 - self.model.num_timesteps / self.model._total_timesteps)


def learn(model: Any, pome: PomeCallback, timesteps: int) -> tuple[Capture, Capture]:
    """Runs ``learn`` with Capture callbacks before (SB3's numbers) and after the callback."""
    before, after = Capture(), Capture()
    model.learn(timesteps, callback=CallbackList([before, pome, after]))
    return before, after


def cartpole(n_envs: int = 2, max_episode_steps: int = 20, seed: int = 0) -> Any:
    return make_vec_env(
        "CartPole-v1",
        n_envs=n_envs,
        seed=seed,
        env_kwargs={"max_episode_steps": max_episode_steps},
    )


def small_ppo(env: Any, policy: str = "MlpPolicy", n_steps: int = 64, **kwargs: Any) -> PPO:
    return PPO(policy, env, n_steps=n_steps, batch_size=64, n_epochs=1, seed=1, **kwargs)


def assert_matches_sb3(before: Capture, after: Capture) -> None:
    assert len(before.advantages) == len(after.advantages) > 0
    for sb3_adv, pome_adv, sb3_ret, pome_ret in zip(
        before.advantages, after.advantages, before.returns, after.returns, strict=True
    ):
        np.testing.assert_allclose(pome_adv, sb3_adv, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(pome_ret, sb3_ret, rtol=1e-5, atol=1e-5)


def one_line_error(excinfo: pytest.ExceptionInfo[BaseException]) -> str:
    message = str(excinfo.value)
    assert "\n" not in message and message
    return message


# ------------------------------------------------------------------------------ import
def test_import_without_sb3_names_the_extra() -> None:
    code = (
        "import sys\n"
        "sys.modules['stable_baselines3'] = None\n"
        "import wrappers\n"
        "assert sys.modules['stable_baselines3'] is None\n"
        "try:\n"
        "    from wrappers.sb3 import PomeCallback\n"
        "except ImportError as exc:\n"
        "    print('IMPORT-ERROR:', exc)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
        timeout=generous(120),
    )
    assert proc.returncode == 0, proc.stderr
    assert 'IMPORT-ERROR: wrappers.sb3 needs stable-baselines3: pip install -e ".[sb3]"' in (
        proc.stdout
    )


# ------------------------------------------------------------ model_free reproduces SB3
def test_model_free_reproduces_sb3_on_cartpole_with_truncations() -> None:
    model = small_ppo(cartpole())
    pome = PomeCallback(target="model_free")
    before, after = learn(model, pome, 3 * 128)
    assert before.truncations >= 3 and before.terminations >= 1
    assert_matches_sb3(before, after)
    assert pome.dynamics_model is None and pome.rollouts == 3
    # The callback kept the raw rewards; SB3's buffer folded γ·V(final obs) into truncated ones.
    rollout = pome.last_rollout
    assert rollout is not None
    truncated = rollout.truncated.numpy()
    assert (rollout.rewards.numpy() == 1.0).all()
    assert truncated.any() and (before.rewards[-1][truncated] != 1.0).all()
    assert (before.rewards[-1][~truncated] == 1.0).all()
    # The true next observation of a truncated step is its final one, not the reset obs.
    t, i = next((t, i) for t, i in np.argwhere(truncated) if t + 1 < len(truncated))
    assert not torch.equal(rollout.next_obs[t, i], rollout.obs[t + 1, i])
    # No dynamics model: its quantities are NaN; the logged alpha is the constant.
    assert np.isnan(after.logged[-1]["pome/model_loss"])
    assert after.logged[-1]["pome/alpha"] == pytest.approx(0.1)


def test_model_free_reproduces_sb3_on_an_atari_frame_stack() -> None:
    # A short time limit (200 frames) puts truncations inside the rollouts; life losses are
    # terminations (EpisodicLifeEnv).
    env = make_atari_vec_env(
        "BreakoutNoFrameskip-v4", n_envs=2, seed=0, env_kwargs={"max_episode_steps": 200}
    )
    assert env.observation_space.shape == (4, 84, 84)
    model = small_ppo(env, "CnnPolicy", n_steps=32)
    pome = PomeCallback(target="model_free")
    before, after = learn(model, pome, 3 * 64)
    assert before.truncations >= 1 and before.terminations >= 1
    assert_matches_sb3(before, after)
    rollout = pome.last_rollout
    assert rollout is not None and rollout.obs.dtype == torch.uint8
    # SB3's layout, channels first: s_{t+1} holds s_t's last three frames first, at episode
    # ends too (VecFrameStack stacks the terminal observation).
    np.testing.assert_array_equal(rollout.next_obs[:, :, :3].numpy(), rollout.obs[:, :, 1:])


def test_model_free_reproduces_sb3_with_a2c_and_vecnormalize_rewards() -> None:
    env = VecNormalize(cartpole(), norm_obs=False, norm_reward=True)
    model = A2C("MlpPolicy", env, n_steps=8, seed=1)
    before, after = learn(model, PomeCallback(target="model_free"), 5 * 16)
    assert before.truncations + before.terminations >= 1
    assert_matches_sb3(before, after)


# ------------------------------------------------------------------------------- POME
def test_pome_on_cartpole_uses_the_model_before_training_it() -> None:
    model = small_ppo(cartpole(), learning_rate=lambda progress: 1e-3 * progress)
    pome = PomeCallback(alpha=0.5, alpha_schedule="linear", seed=3)

    class Around(BaseCallback):
        """Before PomeCallback: copies its dynamics model (not yet trained on this rollout)
        and the policy.
        After it: keeps its result, its rollout and the model's learning rate."""

        def __init__(self) -> None:
            super().__init__()
            self.seen: list[Any] = []

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            if not self.seen or len(self.seen[-1]) == 5:
                snapshots = copy.deepcopy((pome.dynamics_model, self.model.policy))
                self.seen.append(list(snapshots))
            else:
                assert pome.trainer is not None
                self.seen[-1] += [pome.last_result, pome.last_rollout, pome.trainer.lr]

    around = Around()
    before, after = Capture(), Capture()
    model.learn(2 * 128, callback=CallbackList([before, around, pome, around, after]))
    assert isinstance(pome.dynamics_model, VectorDynamicsModel)
    assert len(around.seen) == 2
    for step, (snapshot, policy, result, rollout, lr) in enumerate(around.seen):
        progress = before.progress[step]
        assert progress == pytest.approx(0.5 if step == 0 else 0.0)
        # The buffer holds POME's numbers: returns = advantages + the buffer's values.
        np.testing.assert_array_equal(after.advantages[step], result.advantages.numpy())
        np.testing.assert_allclose(
            after.returns[step], after.advantages[step] + after.values[step]
        )
        # α and the model's learning rate (model_lr=None) follow the schedules.
        assert result.alpha == pytest.approx(0.5 * progress)
        assert lr == pytest.approx(1e-3 * progress)
        assert after.logged[step]["pome/alpha"] == pytest.approx(0.5 * progress)
        # The bonus came from the model as it was before this rollout trained it.
        again = compute_pome(
            rollout,
            value_fn=lambda obs, policy=policy: policy.predict_values(obs).reshape(-1),
            dynamics_model=snapshot,
            gamma=model.gamma,
            gae_lambda=model.gae_lambda,
            alpha=result.alpha,
        )
        torch.testing.assert_close(again.advantages, result.advantages)
    first = around.seen[0][2]
    assert first.bonuses.abs().sum() > 0
    assert not np.allclose(after.advantages[0], before.advantages[0])
    # Rollout 0 trained the model (lr 5e-4); the last one ran at lr 0 (progress 0).
    trained = dict(around.seen[1][0].named_parameters())
    assert any(
        not torch.equal(p, trained[name]) for name, p in around.seen[0][0].named_parameters()
    )

    logged = after.logged[0]
    assert set(POME_KEYS) <= set(logged)
    assert logged["pome/bonus_abs_mean"] == pytest.approx(float(first.bonuses.abs().mean()))
    assert 0 < logged["pome/bonus_to_td_ratio"] <= first.alpha + 1e-6  # the clip bounds it by α
    assert np.isfinite(logged["pome/model_loss"]) and np.isfinite(logged["pome/model_train_loss"])


def test_pome_on_atari_with_cnn_policy_and_the_default_frame_model() -> None:
    env = make_atari_vec_env("BreakoutNoFrameskip-v4", n_envs=2, seed=1)
    model = small_ppo(env, "CnnPolicy", n_steps=32)
    pome = PomeCallback(alpha=0.1, model_lr=1e-3, seed=0)
    _, after = learn(model, pome, 2 * 64)
    assert isinstance(pome.dynamics_model, FrameDynamicsModel)
    assert pome.dynamics_model.obs_shape == (4, 84, 84)
    assert pome.trainer is not None and pome.trainer.lr == 1e-3
    result = pome.last_result
    assert result is not None and result.advantages.shape == (32, 2)
    np.testing.assert_array_equal(after.advantages[-1], result.advantages.numpy())
    np.testing.assert_allclose(after.returns[-1], after.advantages[-1] + after.values[-1])
    for logged in after.logged:
        assert set(POME_KEYS) <= set(logged)
        assert all(np.isfinite(logged[key]) for key in POME_KEYS)
    assert 0 < result.model_loss < 50  # summed over the new frame's 7,056 pixels in [0, 1]
    assert result.bonuses.abs().sum() > 0


def test_continuous_actions_with_vector_observations_are_supported() -> None:
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = small_ppo(env)
    pome = PomeCallback(seed=0)
    learn(model, pome, 64 * 2)
    assert isinstance(pome.dynamics_model, VectorDynamicsModel)
    assert not pome.dynamics_model.discrete_actions
    assert pome.last_rollout is not None and pome.last_rollout.actions.shape == (64, 2, 1)
    assert np.isfinite(pome.last_result.model_loss)


@pytest.mark.parametrize("model_fit", ["background", "process"])
def test_a_deferred_fit_gives_the_inline_numbers(model_fit: str) -> None:
    """The fit beside SB3's ``train()`` and the next rollout: the same advantages in the
    buffer, the same policy and model after ``learn``, the fit's loss logged a rollout later."""
    runs = {}
    for mode in ("inline", model_fit):
        model = small_ppo(cartpole())
        pome = PomeCallback(alpha=0.5, seed=3, model_fit=mode)
        _, after = learn(model, pome, 4 * 128)
        runs[mode] = (model, pome, after)
    (model_a, pome_a, after_a), (model_b, pome_b, after_b) = runs["inline"], runs[model_fit]
    assert len(after_a.advantages) == len(after_b.advantages) == 4
    for a, b in zip(after_a.advantages, after_b.advantages, strict=True):
        np.testing.assert_array_equal(a, b)
    _assert_state_equal(pome_a.state_dict(), pome_b.state_dict())
    _assert_state_equal(model_a.policy.state_dict(), model_b.policy.state_dict())
    inline_losses = [logged["pome/model_train_loss"] for logged in after_a.logged]
    deferred_losses = [logged["pome/model_train_loss"] for logged in after_b.logged]
    assert np.isnan(deferred_losses[0]) and deferred_losses[1:] == inline_losses[:-1]
    assert pome_b._fits.runner is None  # learn's end joined the last fit and stopped its worker


def test_a_process_fit_off_the_cpu_is_refused_when_learn_starts(monkeypatch: Any) -> None:
    model = small_ppo(cartpole())
    monkeypatch.setattr(model, "device", torch.device("meta"))
    with pytest.raises(ValueError, match=r"model_fit='process'.*on meta"):
        model.learn(64, callback=PomeCallback(model_fit="process"))


# ------------------------------------------------------------------------- checkpoints
def _assert_state_equal(a: Any, b: Any) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for key in a:
            _assert_state_equal(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_state_equal(x, y)
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a.cpu(), b.cpu())
    else:
        assert a == b


def test_save_and_load_beside_an_sb3_model(tmp_path: Path) -> None:
    model = small_ppo(cartpole())
    pome = PomeCallback(seed=2)
    model.learn(2 * 128, callback=pome)
    model.save(tmp_path / "ppo")
    pome.save(tmp_path / "ppo.pome.pt")
    saved = pome.state_dict()
    torch.load(tmp_path / "ppo.pome.pt", weights_only=True)  # plain data only

    resumed = PomeCallback(seed=2).load(tmp_path / "ppo.pome.pt")
    _assert_state_equal(resumed.state_dict(), saved)  # kept until learn builds the model
    model2 = PPO.load(tmp_path / "ppo", env=cartpole())
    model2.learn(0, callback=resumed, reset_num_timesteps=False)
    assert resumed.dynamics_model is not None and resumed.rollouts == 2
    _assert_state_equal(resumed.state_dict(), saved)
    model2.learn(128, callback=resumed, reset_num_timesteps=False)
    assert resumed.rollouts == 3

    # α is the new callback's own argument, not the saved one.
    assert PomeCallback(alpha=0.3).load(tmp_path / "ppo.pome.pt").alpha == 0.3
    with pytest.raises(ValueError, match="target"):
        PomeCallback(target="model_free").load_state_dict(saved)
    with pytest.raises(ValueError, match="not a PomeCallback state"):
        PomeCallback().load_state_dict({"weights": 1})


# -------------------------------------------------------------------------- bad input
def test_off_policy_algorithms_are_refused_when_learn_starts() -> None:
    dqn = DQN("MlpPolicy", "CartPole-v1", buffer_size=100, learning_starts=0)
    with pytest.raises(TypeError, match="off-policy") as excinfo:
        dqn.learn(10, callback=PomeCallback())
    one_line_error(excinfo)
    sac = SAC("MlpPolicy", "Pendulum-v1", buffer_size=100, learning_starts=0)
    with pytest.raises(TypeError, match="off-policy"):
        sac.learn(10, callback=PomeCallback())


def test_recurrent_or_custom_rollout_loops_are_refused() -> None:
    class LoopPPO(PPO):  # stands in for sb3-contrib's RecurrentPPO / MaskablePPO
        def collect_rollouts(self, *args: Any, **kwargs: Any) -> bool:
            return super().collect_rollouts(*args, **kwargs)

    with pytest.raises(TypeError, match="collect_rollouts") as excinfo:
        LoopPPO("MlpPolicy", cartpole(), n_steps=64).learn(64, callback=PomeCallback())
    one_line_error(excinfo)

    class OtherBuffer(RolloutBuffer):
        pass

    model = PPO("MlpPolicy", cartpole(), n_steps=64, rollout_buffer_class=OtherBuffer)
    with pytest.raises(TypeError, match="RolloutBuffer"):
        model.learn(64, callback=PomeCallback())

    model = small_ppo(cartpole())
    model.policy.lstm_actor = torch.nn.LSTM(4, 4)  # what a recurrent policy carries
    with pytest.raises(TypeError, match="recurrent"):
        model.learn(64, callback=PomeCallback())


class ImageBoxEnv(gym.Env):
    """Frames with a continuous action: no default dynamics model covers the pair."""

    observation_space = gym.spaces.Box(0, 255, (4, 16, 16), np.uint8)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> Any:
        return self.observation_space.sample(), 0.0, False, False, {}


def test_spaces_the_default_model_does_not_cover_are_refused() -> None:
    model = PPO("MlpPolicy", make_vec_env(ImageBoxEnv, n_envs=1), n_steps=16, batch_size=16)
    with pytest.raises(ValueError, match="dynamics_model") as excinfo:
        model.learn(16, callback=PomeCallback())
    assert one_line_error(excinfo).startswith("PomeCallback: ")
    # model_free needs no model.
    model.learn(16, callback=PomeCallback(target="model_free"))


def test_model_free_reproduces_sb3_with_vecnormalize_of_observations() -> None:
    env = VecNormalize(cartpole(), norm_obs=True, norm_reward=True)
    pome = PomeCallback(target="model_free")
    before, after = learn(small_ppo(env), pome, 2 * 128)
    assert before.truncations >= 1
    assert_matches_sb3(before, after)
    assert pome.last_obs_norm_drift is not None


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"target": "gae"}, ValueError, "unknown target"),
        ({"alpha": -0.1}, ValueError, "alpha"),
        ({"alpha": float("nan")}, ValueError, "alpha"),
        ({"alpha_schedule": "cosine"}, ValueError, "alpha_schedule"),
        ({"dynamics_model": "cnn"}, TypeError, "dynamics_model"),
        ({"model_lr": 0.0}, ValueError, "model_lr"),
        ({"model_lr": "fast"}, TypeError, "model_lr"),
        ({"model_epochs": -1}, ValueError, "model_epochs"),
        ({"model_minibatches": 0}, ValueError, "model_minibatches"),
        ({"model_loss_coef": -1.0}, ValueError, "model_loss_coef"),
        ({"model_fit": "thread"}, ValueError, "model_fit"),
    ],
)
def test_bad_arguments(kwargs: dict[str, Any], error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        PomeCallback(**kwargs)


# ----------------------------------------------------------------- Atari env and example
def load_example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("sb3_pome_example", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_example_runs_on_cartpole(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    summary = load_example().main(
        ["--env", "cartpole", "--timesteps", "256", "--save", str(tmp_path / "run")]
    )
    assert summary["timesteps"] == 256 and summary["episodes"] > 0
    assert "final: env=cartpole target=pome timesteps=256" in capsys.readouterr().out
    assert (tmp_path / "run.zip").exists() and (tmp_path / "run.pome.pt").exists()


@pytest.mark.slow
def test_example_runs_on_atari() -> None:
    summary = load_example().main(["--env", "atari", "--timesteps", "512", "--n-envs", "2"])
    assert summary["timesteps"] == 512 and np.isfinite(summary["model_loss"])


# ------------------------------------------------------------------------------ slow
class LastReturns(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.returns: deque[float] = deque(maxlen=20)

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode" in info:
                self.returns.append(float(info["episode"]["r"]))
        return True


@pytest.mark.slow
def test_sb3_ppo_with_pome_learns_cartpole_as_plain_ppo_does() -> None:
    results = {}
    for name in ("plain", "pome"):
        torch.set_num_threads(1)
        model = PPO("MlpPolicy", "CartPole-v1", seed=1, device="cpu")
        tracker = LastReturns()
        callbacks = [tracker] if name == "plain" else [PomeCallback(alpha=0.1), tracker]
        model.learn(100_000, callback=CallbackList(callbacks))
        results[name] = float(np.mean(tracker.returns))
    print(f"mean return of the last 20 episodes at 100k steps: {results}")
    assert results["plain"] > 150
    assert results["pome"] > 150
    assert results["pome"] >= 0.7 * results["plain"]
