"""POME for Stable-Baselines3: a callback that gives an unmodified SB3 PPO POME's advantages.

:class:`PomeCallback` is a ``stable_baselines3.common.callbacks.BaseCallback``. While SB3
collects a rollout it records what SB3's ``RolloutBuffer`` does not keep: the raw rewards
(SB3 folds ``γ·V(final obs)`` into the reward of a truncated step), the true next
observations (``infos[i]["terminal_observation"]`` at episode ends), and which episode ends
were terminations and which truncations (``infos[i]["TimeLimit.truncated"]``). When the
rollout is complete, after SB3 has computed its own GAE, the callback computes POME's
advantages with :func:`wrappers.compute_pome` (the bonus comes from the dynamics model as it
was before this rollout), writes them over ``rollout_buffer.advantages`` and
``rollout_buffer.returns`` (``returns = advantages + the buffer's values``), and then trains
the dynamics model on the rollout. PPO's ``train()`` then uses them as it would its own.

Usage (a short run; any PPO or A2C with an ``MlpPolicy`` or ``CnnPolicy`` works the same):

    >>> from stable_baselines3 import PPO
    >>> from wrappers.sb3 import PomeCallback
    >>> model = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, n_epochs=1, seed=1)
    >>> pome = PomeCallback(alpha=0.1, seed=1)
    >>> model = model.learn(128, callback=pome)
    >>> pome.last_result.advantages.shape, pome.rollouts
    (torch.Size([64, 1]), 2)

A full run, its dynamics model saved beside the SB3 model and resumed:

    >>> model = PPO("MlpPolicy", "CartPole-v1", seed=1)  # doctest: +SKIP
    >>> model.learn(100_000, callback=pome := PomeCallback(alpha=0.1))  # doctest: +SKIP
    >>> model.save("ppo_cartpole"); pome.save("ppo_cartpole.pome.pt")  # doctest: +SKIP
    >>> model = PPO.load("ppo_cartpole", env=model.get_env())  # doctest: +SKIP
    >>> pome = PomeCallback(alpha=0.1).load("ppo_cartpole.pome.pt")  # doctest: +SKIP
    >>> model.learn(50_000, callback=pome, reset_num_timesteps=False)  # doctest: +SKIP

Supported: SB3's on-policy algorithms that use ``OnPolicyAlgorithm.collect_rollouts`` and a
plain ``RolloutBuffer`` (``PPO`` and ``A2C``), with ``Box`` observations (vectors, or image
stacks such as ``VecFrameStack`` + ``VecTransposeImage`` Atari frames) and any action space
the dynamics model handles (the default models: ``Discrete`` actions, or 1-d ``Box`` actions
with vector observations, e.g. ``PPO("MlpPolicy", "HalfCheetah-v4")``), with or without
``VecNormalize(norm_obs=..., norm_reward=...)`` (rl-zoo3's MuJoCo setting; see
:class:`PomeCallback` for what the model then sees). Refused with one
``TypeError``/``ValueError`` when ``learn`` starts: off-policy algorithms (DQN, SAC, TD3, ...),
recurrent policies and algorithms with their own rollout loop or buffer (sb3-contrib's
``RecurrentPPO``, ``MaskablePPO``), ``Dict`` or other non-``Box`` observations, and spaces the
default dynamics model cannot handle (pass ``dynamics_model=`` then; for instance image
frames under ``VecNormalize(norm_obs=True)``, which SB3 turns into ``float32`` frames).

Needs ``stable-baselines3`` (``pip install -e ".[sb3]"``); ``import wrappers`` does not.

The reward-level bonuses (RND, ICM) have their own callback,
:class:`IntrinsicBonusCallback` (:mod:`wrappers.sb3.intrinsic_callback`, with its intrinsic
critic in :mod:`wrappers.sb3.intrinsic_critic`); it stacks after :class:`PomeCallback`.

The package: :mod:`wrappers.sb3.callback` (:class:`PomeCallback`), :mod:`wrappers.sb3.support`
(what it supports and how it reads SB3's rollout loop) and :mod:`wrappers.sb3.atari`
(:func:`make_atari_vec_env`).
"""

from __future__ import annotations

_EXTRA_HINT = (
    'wrappers.sb3 needs stable-baselines3: pip install -e ".[sb3]" (in the pome checkout)'
)

try:
    import stable_baselines3.common.buffers
    import stable_baselines3.common.callbacks
    import stable_baselines3.common.off_policy_algorithm
    import stable_baselines3.common.on_policy_algorithm
    import stable_baselines3.common.vec_env  # noqa: F401
except ImportError as exc:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(f"{_EXTRA_HINT} ({exc})") from None

from wrappers.sb3.atari import make_atari_vec_env  # noqa: E402
from wrappers.sb3.callback import ALPHA_SCHEDULES, TARGETS, PomeCallback  # noqa: E402
from wrappers.sb3.intrinsic_callback import BONUSES, IntrinsicBonusCallback  # noqa: E402

__all__ = [
    "ALPHA_SCHEDULES",
    "BONUSES",
    "TARGETS",
    "IntrinsicBonusCallback",
    "PomeCallback",
    "make_atari_vec_env",
]
