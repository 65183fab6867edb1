"""The learner's envs as plain data, so that a resumed run continues the games in progress.

:func:`capture` reads the state of a synchronous Gymnasium vector env (``gym.make_vec(...,
vectorization_mode="sync")`` under :class:`~pome_cli.envs.env_wrappers.EpisodeStatistics`)
whose every sub-env holds only plain data: numbers, strings, numpy arrays, and its
``np_random`` generator. That covers Gymnasium's classic-control envs (CartPole, Acrobot,
MountainCar, Pendulum, ...) and its toy-text ones, and its MuJoCo envs (HalfCheetah, Hopper,
Walker2d, ...), whose physics state is read with ``mujoco.mj_getState`` (the
``mjSTATE_INTEGRATION`` state: everything the next step depends on, solver warm start
included). :func:`restore` writes it back into envs built from the same config.

It returns ``None`` (the envs restart on resume) for envs that cannot give their state as
plain data: ale-py's ``AtariVectorEnv`` (the emulators live in C++ threads, with no per-env
state access through the vector env), MinAtar (its games are Python objects), asynchronous
vector envs (each sub-env lives in another process), and any sub-env with an attribute of a
type not known to be plain or harmless. A checkpoint holds only tensors and plain data:
arrays are stored as tensors, and nothing here unpickles an object.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.envs.registration import EnvSpec
from gymnasium.vector import SyncVectorEnv

from pome_cli.envs.env_wrappers import EpisodeStatistics

__all__ = ["ENV_STATE_FORMAT", "capture", "restore"]

ENV_STATE_FORMAT = "pome-env-state-1"

_HARMLESS = (gym.spaces.Space, EnvSpec, np.random.Generator)
"""Attribute types that are no state of the game (or, the generator, saved on its own)."""

_SKIPPED = {"env", "_np_random", "model", "mujoco_renderer"}
"""The link to the wrapped env, the generator (its bit-generator state is saved), and a
MuJoCo env's model and renderer (no state: the physics state is in its ``data``)."""

_MUJOCO_STATE = "__mujoco_state__"


class _NotPlain(Exception):
    """An attribute that is neither plain data nor known to be harmless."""


def _to_plain(value: Any) -> Any:
    """``value`` as checkpoint data (arrays as tensors); :class:`_NotPlain` if it is not."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise _NotPlain
        return {"__ndarray__": torch.from_numpy(np.array(value, copy=True))}
    if isinstance(value, (list, tuple)):
        return {"__seq__": type(value).__name__, "items": [_to_plain(v) for v in value]}
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise _NotPlain
        return {"__dict__": {k: _to_plain(v) for k, v in value.items()}}
    raise _NotPlain


def _from_plain(value: Any) -> Any:
    if isinstance(value, dict):
        if "__ndarray__" in value:
            return value["__ndarray__"].numpy().copy()
        if "__seq__" in value:
            items = [_from_plain(v) for v in value["items"]]
            return tuple(items) if value["__seq__"] == "tuple" else items
        return {k: _from_plain(v) for k, v in value["__dict__"].items()}
    return value


def _layer_state(layer: Any) -> dict[str, Any]:
    """The plain attributes of one wrapper layer or of the unwrapped env."""
    state: dict[str, Any] = {}
    for name, value in vars(layer).items():
        if name in _SKIPPED or isinstance(value, _HARMLESS):
            continue
        if type(value).__name__ == "MjData" and hasattr(layer, "model"):
            state[name] = {_MUJOCO_STATE: torch.from_numpy(_mujoco_state(layer.model, value))}
            continue
        if callable(value) and not isinstance(value, np.ndarray):
            raise _NotPlain
        state[name] = _to_plain(value)
    return state


def _mujoco_state(model: Any, data: Any) -> np.ndarray:
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec), dtype=np.float64)
    mujoco.mj_getState(model, data, state, spec)
    return state


def _set_mujoco_state(model: Any, data: Any, state: np.ndarray) -> None:
    import mujoco

    mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(model, data)  # the quantities derived from it (positions of bodies ...)


def _layers(env: gym.Env) -> list[Any]:
    layers = [env]
    while isinstance(layers[-1], gym.Wrapper):
        layers.append(layers[-1].env)
    return layers


def _vector_parts(envs: Any) -> tuple[EpisodeStatistics, SyncVectorEnv] | None:
    if not isinstance(envs, EpisodeStatistics) or not isinstance(envs.env, SyncVectorEnv):
        return None
    return envs, envs.env


def capture(envs: Any, obs: np.ndarray) -> dict[str, Any] | None:
    """The envs' state and their current observations ``obs`` as plain data, or ``None``
    when the envs cannot give it (see the module's docstring)."""
    parts = _vector_parts(envs)
    if parts is None:
        return None
    stats, vector = parts
    try:
        sub_envs = []
        for env in vector.envs:
            layers = _layers(env)
            generator = layers[-1].np_random
            sub_envs.append({
                "layers": [_layer_state(layer) for layer in layers],
                "types": [type(layer).__name__ for layer in layers],
                "np_random": _to_plain(generator.bit_generator.state),
            })
        return {
            "format": ENV_STATE_FORMAT,
            "obs": _to_plain(np.asarray(obs)),
            "episode_returns": _to_plain(stats._counter.returns),
            "episode_lengths": _to_plain(stats._counter.lengths),
            "sub_envs": sub_envs,
        }
    except _NotPlain:
        return None


def restore(envs: Any, state: dict[str, Any]) -> np.ndarray:
    """Writes a :func:`capture` state into ``envs`` (built from the same config, and reset);
    returns the observations to continue from. ``ValueError`` if it does not fit them."""
    parts = _vector_parts(envs)
    if parts is None or state.get("format") != ENV_STATE_FORMAT:
        raise ValueError("the saved env state does not fit these envs")
    stats, vector = parts
    if len(state["sub_envs"]) != len(vector.envs):
        raise ValueError(
            f"the saved env state has {len(state['sub_envs'])} envs, these have "
            f"{len(vector.envs)}"
        )
    for env, saved in zip(vector.envs, state["sub_envs"], strict=True):
        layers = _layers(env)
        if [type(layer).__name__ for layer in layers] != saved["types"]:
            raise ValueError("the saved env state is of other env wrappers")
        for layer, attributes in zip(layers, saved["layers"], strict=True):
            for name, value in attributes.items():
                if isinstance(value, dict) and _MUJOCO_STATE in value:
                    _set_mujoco_state(layer.model, getattr(layer, name),
                                      value[_MUJOCO_STATE].numpy())
                else:
                    setattr(layer, name, _from_plain(value))
        layers[-1].np_random.bit_generator.state = _from_plain(saved["np_random"])
    stats._counter.returns[:] = _from_plain(state["episode_returns"])
    stats._counter.lengths[:] = _from_plain(state["episode_lengths"])
    return _from_plain(state["obs"])
