"""The toy vector envs of the tests: one class, :class:`ToyVectorEnv`, and its constructors.

A :class:`ToyVectorEnv` owns the vector-env plumbing that POME's tests care about, written once:
``reset`` and ``step``, episode ends on a script, the autoreset flavour, the env's own ``info``
and the final observations. What differs from test to test is the *dynamics*, handed in as
plain functions of one env:

* ``start(i, episode) -> state``: env ``i``'s state at the start of its ``episode``-th episode;
* ``dynamics(i, state, action) -> (next_state, reward)``: one transition (the action as the
  learner passed it, unconverted);
* ``observe(state) -> obs`` (default: the state itself), for envs whose observation is a
  rendering of a smaller state;
* ``schedules[i]``: env ``i``'s cycle of episodes, each ``(length in transitions, "terminated"
  or "truncated")``; an empty cycle never ends. ``len(schedules)`` is the number of envs.

``mode`` picks how an episode end is reported, the three flavours the wrapper reads:

* ``"same_step_object"``: SAME_STEP autoreset; the step that ends an episode returns the reset
  observation, and ``info["final_obs"]`` is a Gymnasium-style object array (``None`` in the
  envs that did not end) with its ``_final_obs`` mask;
* ``"same_step_dense"``: SAME_STEP with ``info["final_obs"]`` a dense ``(num_envs, *obs_shape)``
  array whose rows of envs that did not end hold ``junk``, the way ale-py's ``AtariVectorEnv``
  reports it; with its ``_final_obs`` mask unless ``final_obs_mask=False``;
* ``"next_step"``: NEXT_STEP autoreset; the step after an episode end is the reset (reward 0,
  neither terminated nor truncated) and returns the next episode's start.

Each constructor's dynamics work on the state as stored (in float32, or in float64 and then
rounded to float32, as its docstring says), so that its transitions are exactly the numbers the
tests' hand-written references expect. The constructors below (:meth:`~ToyVectorEnv.affine`
and its continuous-action twin :meth:`~ToyVectorEnv.affine_box`,
:meth:`~ToyVectorEnv.forced_actions`, :meth:`~ToyVectorEnv.chain`, :meth:`~ToyVectorEnv.table`,
:meth:`~ToyVectorEnv.walker`, :meth:`~ToyVectorEnv.noise_frames`, :meth:`~ToyVectorEnv.stub`) are
the envs the tests use; a new test env is a new constructor of a few lines, not a new
``VectorEnv`` subclass.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from wrappers import FORCED_ACTION_KEY

MODES = ("same_step_object", "same_step_dense", "next_step")
JUNK = 1e6  # the rows of a dense final_obs whose env did not end

# A cycle of episodes: (length in transitions, "terminated" or "truncated") each.
Schedule = tuple[tuple[int, str], ...]


def alternating(lengths: Sequence[int]) -> tuple[Schedule, ...]:
    """Per env, episodes of ``lengths[i]`` transitions that end terminated, truncated, … in turn."""
    return tuple(((n, "terminated"), (n, "truncated")) for n in lengths)


class ToyVectorEnv(VectorEnv):
    """A deterministic, scripted vector env (see the module docstring).

    Besides the VectorEnv API it exposes, for ``step_info`` and for tests: ``steps`` (calls to
    ``step`` since the last reset), and per env ``episode`` (episodes begun before the current
    one), ``elapsed`` (transitions into the current episode), ``pending_reset`` (NEXT_STEP: the
    next step is the reset) and ``states``. The observations returned are fresh arrays, never
    views of the state.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        *,
        start: Callable[[int, int], Any],
        dynamics: Callable[[int, Any, Any], tuple[Any, float]],
        schedules: Sequence[Schedule],
        mode: str = "same_step_object",
        observe: Callable[[Any], np.ndarray] | None = None,
        final_obs_mask: bool = True,
        junk: float = JUNK,
        step_info: Callable[[ToyVectorEnv], dict[str, Any]] | None = None,
        reset_info: dict[str, Any] | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, not {mode!r}")
        self.mode = mode
        self.schedules = tuple(schedules)
        self.num_envs = len(self.schedules)
        self.single_observation_space = observation_space
        self.single_action_space = action_space
        self.observation_space = batch_space(observation_space, self.num_envs)
        self.action_space = batch_space(action_space, self.num_envs)
        autoreset = AutoresetMode.NEXT_STEP if mode == "next_step" else AutoresetMode.SAME_STEP
        self.metadata = {"autoreset_mode": autoreset} if metadata is None else metadata
        self._start, self._dynamics = start, dynamics
        self._observe = observe or (lambda state: state)
        self.final_obs_mask, self.junk = final_obs_mask, junk
        self._step_info = step_info or (lambda env: {})
        self._reset_info = reset_info or {}
        self.steps = 0
        self.episode = np.zeros(self.num_envs, dtype=np.int64)
        self.elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self.pending_reset = np.zeros(self.num_envs, dtype=bool)  # NEXT_STEP only
        self.states: list[Any] = []

    def _obs(self) -> np.ndarray:
        return np.stack([self._observe(s) for s in self.states])

    def _ending(self, i: int) -> str | None:
        """How env ``i``'s episode ends after its latest transition, or None if it goes on."""
        cycle = self.schedules[i]
        if not cycle:
            return None
        length, how = cycle[int(self.episode[i]) % len(cycle)]
        return how if self.elapsed[i] == length else None

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Back to every env's first episode (deterministic: ``seed`` is ignored)."""
        self.steps = 0
        self.episode[:] = 0
        self.elapsed[:] = 0
        self.pending_reset[:] = False
        self.states = [self._start(i, 0) for i in range(self.num_envs)]
        return self._obs(), dict(self._reset_info)

    def _begin_episode(self, i: int) -> None:
        self.episode[i] += 1
        self.elapsed[i] = 0
        self.states[i] = self._start(i, int(self.episode[i]))

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions)
        n = self.num_envs
        self.steps += 1
        rewards = np.zeros(n, dtype=np.float32)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        finals: dict[int, np.ndarray] = {}
        for i in range(n):
            if self.pending_reset[i]:  # NEXT_STEP: this step is the reset
                self.pending_reset[i] = False
                self._begin_episode(i)
                continue
            nxt, rewards[i] = self._dynamics(i, self.states[i], actions[i])
            self.elapsed[i] += 1
            how = self._ending(i)
            terminated[i], truncated[i] = how == "terminated", how == "truncated"
            if how is not None and self.mode == "next_step":
                self.states[i] = nxt
                self.pending_reset[i] = True
            elif how is not None:  # SAME_STEP: report nxt as final_obs, return the reset
                finals[i] = self._observe(nxt)
                self._begin_episode(i)
            else:
                self.states[i] = nxt
        info = self._step_info(self)
        if finals:
            info.update(self._final_obs_info(finals))
        return self._obs(), rewards, terminated, truncated, info

    def _final_obs_info(self, finals: dict[int, np.ndarray]) -> dict[str, Any]:
        n = self.num_envs
        if self.mode == "same_step_object":
            final_obs = np.full(n, None, dtype=object)
        else:
            shape, dtype = self.single_observation_space.shape, self.single_observation_space.dtype
            final_obs = np.full((n, *shape), self.junk, dtype=dtype)
        mask = np.zeros(n, dtype=bool)
        for i, obs in finals.items():
            final_obs[i], mask[i] = obs, True
        if self.mode == "same_step_dense" and not self.final_obs_mask:
            return {"final_obs": final_obs}
        return {"final_obs": final_obs, "_final_obs": mask}

    # ------------------------------------------------------------------ the tests' envs
    @classmethod
    def affine(
        cls,
        mode: str,
        schedules: Sequence[Schedule],
        *,
        final_obs_mask: bool = True,
        report_elapsed: bool = False,
    ) -> ToyVectorEnv:
        """2-d float states in ``[-50, 50]``, 3 actions, affine dynamics (float64, then float32):

        ``s_0 = (0.3 i − 0.2 + 0.11 e, −0.4 + 0.17 i + 0.05 e)`` for env ``i``'s episode ``e``,
        ``s' = (0.8 s_0 + 0.1 (a + 1) + 0.02 i, 0.9 s_1 − 0.15 a + 0.3)``,
        ``r = s_0 − 0.5 s_1 + 0.25 a + 0.1 i``.

        ``report_elapsed`` puts ``elapsed`` in every step's info (the env's own info entry).
        """

        def start(i: int, e: int) -> np.ndarray:
            return np.array([0.3 * i - 0.2 + 0.11 * e, -0.4 + 0.17 * i + 0.05 * e], np.float32)

        def dynamics(i: int, state: np.ndarray, action: Any) -> tuple[np.ndarray, float]:
            a, s = float(action), state.astype(np.float64)
            nxt = np.array(
                [0.8 * s[0] + 0.1 * (a + 1.0) + 0.02 * i, 0.9 * s[1] - 0.15 * a + 0.3], np.float32
            )
            return nxt, s[0] - 0.5 * s[1] + 0.25 * a + 0.1 * i

        return cls(
            spaces.Box(-50.0, 50.0, (2,), np.float32),
            spaces.Discrete(3),
            start=start,
            dynamics=dynamics,
            schedules=schedules,
            mode=mode,
            final_obs_mask=final_obs_mask,
            step_info=(lambda env: {"elapsed": env.elapsed.copy()}) if report_elapsed else None,
        )

    @classmethod
    def affine_box(
        cls,
        mode: str,
        schedules: Sequence[Schedule],
        *,
        action_dim: int = 2,
        final_obs_mask: bool = True,
    ) -> ToyVectorEnv:
        """:meth:`affine` with a continuous action: a ``Box(-1, 1, (action_dim,))`` float32
        action, 2-d float states in ``[-50, 50]`` (float64 dynamics, then float32):

        ``s_0 = (0.3 i − 0.2 + 0.11 e, −0.4 + 0.17 i + 0.05 e)`` for env ``i``'s episode ``e``,
        ``s' = (0.8 s_0 + a·p + 0.25, 0.9 s_1 + a·q + 0.3)``, ``r = s_0 − 0.5 s_1 + a·u −
        0.1 ‖a‖²`` with :meth:`box_coefficients` ``p, q, u``. The action is used as passed
        (as float64, not clipped to the bounds).
        """
        push_0, push_1, reward_u = cls.box_coefficients(action_dim)

        def start(i: int, e: int) -> np.ndarray:
            return np.array([0.3 * i - 0.2 + 0.11 * e, -0.4 + 0.17 * i + 0.05 * e], np.float32)

        def dynamics(i: int, state: np.ndarray, action: Any) -> tuple[np.ndarray, float]:
            a = np.asarray(action, dtype=np.float64).reshape(action_dim)
            s = state.astype(np.float64)
            nxt = np.array([0.8 * s[0] + a @ push_0 + 0.25, 0.9 * s[1] + a @ push_1 + 0.3],
                           np.float32)
            return nxt, s[0] - 0.5 * s[1] + a @ reward_u - 0.1 * (a @ a)

        return cls(
            spaces.Box(-50.0, 50.0, (2,), np.float32),
            spaces.Box(-1.0, 1.0, (action_dim,), np.float32),
            start=start,
            dynamics=dynamics,
            schedules=schedules,
            mode=mode,
            final_obs_mask=final_obs_mask,
        )

    @staticmethod
    def box_coefficients(action_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`affine_box`'s ``p_j = 0.3 (−0.5)^j``, ``q_j = −0.2 / (j + 1)`` and
        ``u_j = 0.25 (−0.6)^j``, float64 ``(action_dim,)`` each."""
        j = np.arange(action_dim, dtype=np.float64)
        return 0.3 * (-0.5) ** j, -0.2 / (j + 1.0), 0.25 * (-0.6) ** j

    @classmethod
    def forced_actions(cls, mode: str = "same_step_object") -> ToyVectorEnv:
        """3 envs, unbounded 2-d float states, 3 actions (float32 dynamics):

        ``s_0 = (0.1 i + 0.3 e, −0.2 i)``, ``s' = (0.9 s_0 + 0.2 a, 0.5 s_1 − 0.1 a + 0.05)``,
        ``r = a − s_0``; env ``i``'s episodes last ``3 + i`` transitions and end terminated and
        truncated in turn. Env 0 reports a forced action (``FORCED_ACTION_KEY``) every 4th step.
        """

        def dynamics(i: int, s: np.ndarray, action: Any) -> tuple[np.ndarray, float]:
            a = float(action)
            nxt = np.array([0.9 * s[0] + 0.2 * a, 0.5 * s[1] - 0.1 * a + 0.05], dtype=np.float32)
            return nxt, a - s[0]

        return cls(
            spaces.Box(-np.inf, np.inf, (2,), np.float32),
            spaces.Discrete(3),
            start=lambda i, e: np.array([0.1 * i + 0.3 * e, -0.2 * i], dtype=np.float32),
            dynamics=dynamics,
            schedules=alternating([3, 4, 5]),
            mode=mode,
            step_info=lambda env: {
                FORCED_ACTION_KEY: np.array([env.steps % 4 == 0, False, False])
            },
        )

    @classmethod
    def chain(cls, lengths: Sequence[int] = (3, 4), mode: str = "same_step_object") -> ToyVectorEnv:
        """A chain in ``[-10, 10]²`` with 2 actions: ``s' = 0.9 s + 0.1 a``, ``r = s_0 + a``,
        ``s_0 = (0.1 i + 0.05 e, −0.2 + 0.03 e)``; env ``i``'s episodes last ``lengths[i]``
        transitions, terminated and truncated in turn."""

        def dynamics(i: int, s: np.ndarray, action: Any) -> tuple[np.ndarray, float]:
            a = float(action)
            return (0.9 * s + 0.1 * a).astype(np.float32), s[0] + a

        return cls(
            spaces.Box(-10.0, 10.0, (2,), np.float32),
            spaces.Discrete(2),
            start=lambda i, e: np.array([0.1 * i + 0.05 * e, -0.2 + 0.03 * e], np.float32),
            dynamics=dynamics,
            schedules=alternating(lengths),
            mode=mode,
        )

    @classmethod
    def table(cls, rewards: np.ndarray) -> ToyVectorEnv:
        """Episodes that never end; env ``i`` observes ``(t, i)`` at step ``t`` and gets reward
        ``rewards[t mod T, i]`` whatever it does (SAME_STEP, 2 actions)."""
        table = np.asarray(rewards)

        def dynamics(i: int, s: np.ndarray, action: Any) -> tuple[np.ndarray, float]:
            t = int(s[0])
            return np.array([t + 1, i], np.float32), table[t % len(table), i]

        return cls(
            spaces.Box(0.0, 100.0, (2,), np.float32),
            spaces.Discrete(2),
            start=lambda i, e: np.array([0, i], np.float32),
            dynamics=dynamics,
            schedules=((),) * table.shape[1],
        )

    @classmethod
    def walker(cls, kind: str, num_envs: int = 4) -> ToyVectorEnv:
        """Deterministic dynamics a model can learn, 4 actions, reward ``[a = 2] − 0.5 [a = 3]``;
        every episode truncates after 12 transitions (SAME_STEP, object ``final_obs``).

        ``kind="vector"``: 3-d float states in ``[-5, 5]``, ``s_0 = (0.5 − 0.2 i, 0.1 i, −0.3)``,
        ``s' = 0.9 s + push_a + 0.05 roll(s, 1)``. ``kind="grid"``: a pixel walking (with
        wrap-around) on channel 0 of a ``10×10×2`` boolean grid from ``(i, 3i) mod 10``, channel 1
        a fixed wall pattern.
        """
        pushes = np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, -0.1, 0.05]])
        moves = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])

        def reward(action: Any) -> float:
            return float(action == 2) - 0.5 * float(action == 3)

        if kind == "vector":
            obs_space = spaces.Box(-5.0, 5.0, (3,), np.float32)
            observe = None

            def start(i: int, e: int) -> np.ndarray:
                return np.array([0.5 - 0.2 * i, 0.1 * i, -0.3], np.float32)

            def dynamics(i: int, s: np.ndarray, action: Any) -> tuple[np.ndarray, float]:
                nxt = 0.9 * s + pushes[int(action)] + 0.05 * np.roll(s, 1)
                return nxt.astype(np.float32), reward(action)

        else:
            obs_space = spaces.Box(0, 1, (10, 10, 2), bool)

            def observe(position: np.ndarray) -> np.ndarray:
                grid = np.zeros((10, 10, 2), bool)
                grid[int(position[0]), int(position[1]), 0] = True
                grid[::3, 5, 1] = True
                return grid

            def start(i: int, e: int) -> np.ndarray:
                return np.array([i % 10, (3 * i) % 10])

            def dynamics(i: int, s: np.ndarray, action: Any) -> tuple[np.ndarray, float]:
                return (s + moves[int(action)]) % 10, reward(action)

        return cls(
            obs_space,
            spaces.Discrete(4),
            start=start,
            dynamics=dynamics,
            observe=observe,
            schedules=(((12, "truncated"),),) * num_envs,
        )

    @classmethod
    def noise_frames(cls, seed: int = 0) -> ToyVectorEnv:
        """2 envs of random channels-last uint8 frame stacks ``(84, 84, 4)``, 4 actions, reward 1;
        env 0 truncates every 3 steps (SAME_STEP, dense ``final_obs`` with its mask, rows of 0).

        The one env here with random observations: each start and each transition draws a new
        stack from a generator seeded once, at construction.
        """
        rng = np.random.default_rng(seed)

        def frame() -> np.ndarray:
            return rng.integers(0, 256, (84, 84, 4), dtype=np.uint8)

        return cls(
            spaces.Box(0, 255, (84, 84, 4), np.uint8),
            spaces.Discrete(4),
            start=lambda i, e: frame(),
            dynamics=lambda i, s, action: (frame(), 1.0),
            schedules=(((3, "truncated"),), ()),
            mode="same_step_dense",
            junk=0,
        )

    @classmethod
    def stub(
        cls,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        *,
        metadata: dict[str, Any] | None = None,
        reset_info: dict[str, Any] | None = None,
        step_info: dict[str, Any] | None = None,
    ) -> ToyVectorEnv:
        """2 envs that never end, observe zeros of shape ``(3,)`` (whatever the spaces say) and
        get reward 0; spaces (default ``Box(-1, 1, (3,))`` and ``Discrete(2)``), metadata and the
        infos returned are settable, for the arguments and envs the wrapper refuses."""
        extra = dict(step_info or {})
        return cls(
            observation_space or spaces.Box(-1.0, 1.0, (3,), np.float32),
            action_space or spaces.Discrete(2),
            start=lambda i, e: np.zeros(3, np.float32),
            dynamics=lambda i, s, action: (s, 0.0),
            schedules=((), ()),
            metadata=metadata,
            reset_info=reset_info,
            step_info=lambda env: dict(extra),
        )
