"""Rollouts of a :class:`~wrappers.PomeVectorWrapper` recorded as the test itself saw them.

A test steps the wrapper with a fixed action sequence, keeps what ``step()`` returned (the true
next states included: a SAME_STEP episode end's ``final_obs``) and compares the wrapper's
``info["pome"]`` with a float64 reference computed from that record
(:func:`tests.paper_reference.paper_quantities`), or with what the core computes on the rollout
the wrapper handed to it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from wrappers import PomeVectorWrapper

ActionFn = Callable[[int, int], np.ndarray]
"""``actions_fn(step, num_envs)``: the actions of one step, ``step`` counted from the reset."""


@dataclass
class Record:
    """What the test itself saw during one rollout, shapes ``(num_steps, num_envs, ...)``."""

    obs: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[np.ndarray] = field(default_factory=list)
    terminated: list[np.ndarray] = field(default_factory=list)
    truncated: list[np.ndarray] = field(default_factory=list)
    next_obs: list[np.ndarray] = field(default_factory=list)
    valid: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """The record as stacked arrays: observations and rewards in float64."""
        return {
            "obs": np.stack(self.obs).astype(np.float64),
            "actions": np.stack(self.actions),
            "rewards": np.stack(self.rewards).astype(np.float64),
            "terminated": np.stack(self.terminated),
            "truncated": np.stack(self.truncated),
            "next_obs": np.stack(self.next_obs).astype(np.float64),
            "valid": np.stack(self.valid),
        }


class RolloutRecorder:
    """Steps a wrapper with ``actions_fn`` (values from ``provide``, if given); records rollouts."""

    def __init__(
        self,
        wrapper: PomeVectorWrapper,
        actions_fn: ActionFn,
        provide: Callable[[np.ndarray], Any] | None = None,
    ) -> None:
        self.wrapper = wrapper
        self.actions_fn = actions_fn
        self.provide = provide
        self.obs: np.ndarray | None = None
        self.prev_done = np.zeros(wrapper.num_envs, dtype=bool)
        self.step = 0

    def reset(self, **kwargs: Any) -> None:
        """Resets the wrapper (``reset(**kwargs)``) and the step count to 0."""
        self.obs, _ = self.wrapper.reset(**kwargs)
        self.prev_done = np.zeros(self.wrapper.num_envs, dtype=bool)
        self.step = 0

    def rollout(self) -> tuple[Record, list[dict[str, Any]]]:
        """Steps one rollout; returns its record (true next states included) and its infos."""
        wrapper = self.wrapper
        assert self.obs is not None, "reset() first"
        same_step = wrapper.autoreset_mode == AutoresetMode.SAME_STEP
        rec = Record()
        infos: list[dict[str, Any]] = []
        for _ in range(wrapper.num_steps):
            actions = self.actions_fn(self.step, wrapper.num_envs)
            if self.provide is not None:
                wrapper.provide_values(self.provide(self.obs))
            next_obs, rewards, terminated, truncated, info = wrapper.step(actions)
            done = terminated | truncated
            true_next = np.array(next_obs, dtype=np.float64, copy=True)
            if same_step:
                for i in np.flatnonzero(done):
                    true_next[i] = info["final_obs"][i]
                rec.valid.append(np.ones(wrapper.num_envs, dtype=bool))
            else:
                rec.valid.append(~self.prev_done)
            rec.obs.append(np.asarray(self.obs))
            rec.actions.append(np.array(actions, copy=True))
            rec.rewards.append(np.asarray(rewards))
            rec.terminated.append(np.asarray(terminated))
            rec.truncated.append(np.asarray(truncated))
            rec.next_obs.append(true_next)
            self.prev_done = done
            self.obs = next_obs
            infos.append(info)
            self.step += 1
        return rec, infos


def record_rollouts(
    wrapper: PomeVectorWrapper,
    num_rollouts: int,
    actions_fn: ActionFn,
    provide: Callable[[np.ndarray], Any] | None = None,
) -> tuple[list[Record], list[dict[str, Any]], list[dict[str, Any]]]:
    """Records ``num_rollouts`` rollouts from a reset: records, last-step POME infos, all infos."""
    recorder = RolloutRecorder(wrapper, actions_fn, provide)
    recorder.reset(seed=0)
    records: list[Record] = []
    results: list[dict[str, Any]] = []
    infos: list[dict[str, Any]] = []
    for _ in range(num_rollouts):
        rec, rollout_infos = recorder.rollout()
        records.append(rec)
        results.append(rollout_infos[-1][wrapper.info_key])
        infos.extend(rollout_infos)
    return records, results, infos


def truncation_final_and_reset_obs(
    arrays: Sequence[dict[str, np.ndarray]], reset_offset: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(true final obs, reset obs ``reset_offset`` steps on) of each truncation inside a rollout."""
    pairs: list[tuple[np.ndarray, np.ndarray]] = []
    for a in arrays:
        for t, i in zip(*np.nonzero(a["truncated"]), strict=True):
            if t + reset_offset < len(a["obs"]):
                pairs.append((a["next_obs"][t, i], a["obs"][t + reset_offset, i]))
    return pairs


def assert_infos_equal(a: dict[str, Any], b: dict[str, Any], skip: tuple[str, ...] = ()) -> None:
    """Asserts two ``info["pome"]`` dicts are equal key by key (NaN equals NaN) but for ``skip``."""
    assert list(a) == list(b)
    for key in a:
        if key in skip:
            continue
        if isinstance(a[key], np.ndarray):
            assert a[key].dtype == b[key].dtype, key
            assert np.array_equal(a[key], b[key], equal_nan=True), key
        else:
            assert a[key] == b[key] or (np.isnan(a[key]) and np.isnan(b[key])), key
