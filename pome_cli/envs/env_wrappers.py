"""Vector wrappers that turn raw envs into what the learner consumes.

* :class:`AtariLearningSignals`: over ale-py's ``AtariVectorEnv`` (SAME_STEP, unclipped
  rewards, no life-loss signals), adds the ppo2 protocol's learning signals, a lost life as a
  terminal and sign-clipped rewards, while recording each game's raw score over all its lives.
* :class:`EpisodeStatistics`: episode returns and lengths of a SAME_STEP env (and, with
  ``record_success``, whether each succeeded: MiniGrid's episodes).

Both report finished episodes as ``info["episode"] = {"r": returns, "l": lengths}`` with the
``info["_episode"]`` mask, the layout of Gymnasium's ``RecordEpisodeStatistics``;
:class:`EpisodeStatistics` with ``record_success`` adds ``info["episode"]["s"]``. Under
SAME_STEP autoreset every ``step()`` is one transition, so an episode's length is the number
of steps up to and including the one that ended it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from wrappers import FORCED_ACTION_KEY

__all__ = ["AtariLearningSignals", "EpisodeStatistics"]


def _relaunch_actions(action_set: list[Any] | None) -> tuple[int, ...]:
    """ppo2's relaunch after a lost life, as indices of the minimal action set.

    ``EpisodicLifeEnv.reset`` takes one step of action 0 (NOOP), then ``FireResetEnv.reset``
    takes actions 1 (FIRE) and 2; ``FireResetEnv`` wraps only games whose action meanings
    include FIRE (and checks that FIRE is action 1). Games without FIRE: no forced steps.
    """
    if action_set is None:
        raise ValueError("fire_on_life_loss needs the game's action set")
    names = [getattr(a, "name", str(a)).upper() for a in action_set]
    if "FIRE" not in names:
        return ()
    if names.index("FIRE") != 1 or len(names) < 3 or names[0] != "NOOP":
        raise ValueError(f"unexpected action set for FIRE relaunch: {names}")
    return (0, 1, 2)


def _require_same_step(env: VectorEnv, who: str) -> None:
    mode = env.metadata.get("autoreset_mode")
    if mode is None or AutoresetMode(mode) != AutoresetMode.SAME_STEP:
        raise ValueError(f"{who} needs a SAME_STEP autoreset env, got {mode}")


class _EpisodeCounter:
    """Per-env running return and length; emits the finished ones."""

    def __init__(self, num_envs: int) -> None:
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.lengths = np.zeros(num_envs, dtype=np.int64)

    def reset(self) -> None:
        self.returns[:] = 0.0
        self.lengths[:] = 0

    def add(self, rewards: np.ndarray, ended: np.ndarray, info: dict[str, Any]) -> None:
        self.returns += rewards
        self.lengths += 1
        if ended.any():
            info["episode"] = {
                "r": np.where(ended, self.returns, 0.0),
                "l": np.where(ended, self.lengths, 0),
            }
            info["_episode"] = ended.copy()
            self.returns[ended] = 0.0
            self.lengths[ended] = 0


class EpisodeStatistics(VectorWrapper):
    """Records the return and length of every finished episode of a SAME_STEP env.

    ``record_success``: also whether each succeeded, ``info["episode"]["s"]`` (bool): it
    terminated (not truncated alone) with a positive reward on its last step, MiniGrid's
    success (its only reward, ``1 − 0.9·steps/max_steps``, comes when the goal is reached).
    """

    def __init__(self, env: VectorEnv, *, record_success: bool = False) -> None:
        super().__init__(env)
        _require_same_step(env, "EpisodeStatistics")
        self._counter = _EpisodeCounter(self.num_envs)
        self.record_success = record_success

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._counter.reset()
        return self.env.reset(**kwargs)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        if "episode" in info:
            raise ValueError("info key 'episode' is already used by the wrapped env")
        info = dict(info)
        ended = terminated | truncated
        self._counter.add(np.asarray(rewards, np.float64), ended, info)
        if self.record_success and ended.any():
            info["episode"]["s"] = np.asarray(terminated, bool) & (np.asarray(rewards) > 0)
        return obs, rewards, terminated, truncated, info


class AtariLearningSignals(VectorWrapper):
    """Life-loss terminals and clipped rewards for learning; raw whole-game scores for logs.

    The wrapped ``AtariVectorEnv`` must run with ``autoreset_mode=SAME_STEP``,
    ``reward_clipping=False``, ``episodic_life=False`` and ``life_loss_info=False``: it then
    ends an episode only at game over or at the frame cap, and its rewards are raw points.
    This wrapper

    * reports ``terminated`` when a life is lost (``life_loss_terminal``), without resetting:
      the game continues from the same state, which is also the true next observation, so
      ``info["final_obs"]`` holds it for those envs;
    * returns ``sign(reward)`` (``clip_rewards``);
    * records each game's raw score and length (agent steps) over all its lives in
      ``info["episode"]`` when the game ends, and the raw rewards in ``info["raw_reward"]``;
    * with ``fire_on_life_loss`` (games whose action set has FIRE), relaunches the game after
      every lost life as ppo2's ``FireResetEnv`` over ``EpisodicLifeEnv`` does: the next
      three steps of that env execute NOOP (``EpisodicLifeEnv``'s reset step), FIRE and
      action 2, in place of the agent's actions. A vector env steps all its envs at once, so
      these steps cannot be hidden as ppo2 hides them; they are marked instead with
      ``info["forced_action"]`` (``True`` for that env), which makes them no transition for
      :class:`~wrappers.PomeVectorWrapper` (``valid = False``: no advantage, no policy or
      value loss, no model training), as they are invisible to ppo2's learner. Their raw
      rewards still count in the game's score and their steps in its length. A game that ends
      during them ends as usual, and the forced steps stop.
    """

    def __init__(
        self,
        env: VectorEnv,
        *,
        life_loss_terminal: bool = True,
        clip_rewards: bool = True,
        fire_on_life_loss: bool = False,
        action_set: list[Any] | None = None,
    ) -> None:
        super().__init__(env)
        _require_same_step(env, "AtariLearningSignals")
        self.life_loss_terminal = life_loss_terminal
        self.clip_rewards = clip_rewards
        self._counter = _EpisodeCounter(self.num_envs)
        self._lives = np.zeros(self.num_envs, dtype=np.int64)
        self.relaunch_actions = _relaunch_actions(action_set) if fire_on_life_loss else ()
        """The actions forced after a lost life: (NOOP, FIRE, 2) in FIRE games, else none."""
        self._forced_left = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._counter.reset()
        self._lives[:] = info["lives"]
        self._forced_left[:] = 0
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        forced = self._forced_left > 0
        if forced.any():
            actions = np.array(actions, copy=True)
            sequence = np.asarray(self.relaunch_actions, dtype=actions.dtype)
            position = len(sequence) - self._forced_left[forced]
            actions[forced] = sequence[position]
            self._forced_left[forced] -= 1
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        info = dict(info)
        if self.relaunch_actions:
            info[FORCED_ACTION_KEY] = forced
        lives = np.asarray(info["lives"], dtype=np.int64)
        game_over = terminated | truncated
        life_lost = (lives < self._lives) & ~game_over
        self._lives[:] = lives
        self._forced_left[game_over] = 0
        if self.relaunch_actions:
            self._forced_left[life_lost] = len(self.relaunch_actions)
        raw = np.asarray(rewards, dtype=np.float64)
        info["raw_reward"] = raw
        self._counter.add(raw, game_over, info)

        learn_terminated = terminated | life_lost if self.life_loss_terminal else terminated
        dones = learn_terminated | truncated
        if dones.any():
            # ale-py's dense final_obs is meaningful only for the envs that reset.
            final_obs = obs.copy()
            if game_over.any():
                final_obs[game_over] = info["final_obs"][game_over]
            info["final_obs"] = final_obs
            info["_final_obs"] = dones
        else:
            info.pop("final_obs", None)
        out_rewards = np.sign(raw).astype(np.float32) if self.clip_rewards else raw.astype(
            np.float32
        )
        return obs, out_rewards, learn_terminated, truncated, info
