"""The recording both :class:`PomeVectorWrapper` and the intrinsic-bonus wrappers inherit from
:class:`RecordingVectorWrapper`: each wrapper's own words in the refusals, the provided values
checked alike, and the results at the same steps, whichever wrapper records."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

from tests.toy_envs import ToyVectorEnv
from wrappers import PomeVectorWrapper
from wrappers.intrinsic import ICMVectorWrapper, RNDVectorWrapper
from wrappers.recording_wrapper import RecordingVectorWrapper


def zero_value(obs: torch.Tensor) -> torch.Tensor:
    return torch.zeros(len(obs))


def pome(env: Any, **kwargs: Any) -> PomeVectorWrapper:
    return PomeVectorWrapper(env, zero_value, num_steps=3, seed=0, **kwargs)


def rnd(env: Any, **kwargs: Any) -> RNDVectorWrapper:
    return RNDVectorWrapper(env, num_steps=3, feature_dim=4, seed=0, **kwargs)


def icm(env: Any, **kwargs: Any) -> ICMVectorWrapper:
    return ICMVectorWrapper(env, num_steps=3, feature_dim=4, seed=0, **kwargs)


MAKERS = [pome, rnd, icm]
IDS = ["pome", "rnd", "icm"]
DISABLED = {
    pome: "PomeVectorWrapper needs an env that resets itself: autoreset mode DISABLED is not "
          "supported, use SAME_STEP (recommended) or NEXT_STEP",
    rnd: "an intrinsic-bonus wrapper needs an env that resets itself: autoreset mode DISABLED "
         "is not supported, use SAME_STEP or NEXT_STEP",
}
DISABLED[icm] = DISABLED[rnd]
FINAL_OBS_USE = {
    pome: "is needed to bootstrap truncations and to train the model",
    rnd: "is what the bonus is computed on",
}
FINAL_OBS_USE[icm] = FINAL_OBS_USE[rnd]

Make = Callable[..., RecordingVectorWrapper]


class EndsWithoutFinalObs(ToyVectorEnv):
    def step(self, actions: np.ndarray) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, reward, _, truncated, info = super().step(actions)
        return obs, reward, np.ones(2, bool), truncated, info


@pytest.mark.parametrize("make", MAKERS, ids=IDS)
def test_each_wrapper_refuses_in_its_own_words(make: Make) -> None:
    env = ToyVectorEnv.stub(metadata={"autoreset_mode": AutoresetMode.DISABLED})
    with pytest.raises(ValueError) as disabled:
        make(env)
    assert str(disabled.value) == DISABLED[make]
    with pytest.raises(ValueError, match="has no 'autoreset_mode'"):
        make(ToyVectorEnv.stub(metadata={}))
    wrapper = make(EndsWithoutFinalObs.stub())
    wrapper.reset()
    with pytest.raises(RuntimeError) as no_final:
        wrapper.step(np.zeros(2, np.int64))
    assert str(no_final.value) == (
        "a SAME_STEP env ended an episode without info['final_obs']; the true final "
        f"observation {FINAL_OBS_USE[make]}")


@pytest.mark.parametrize("make", MAKERS, ids=IDS)
def test_the_recording_is_the_same_for_every_wrapper(make: Make) -> None:
    wrapper = make(ToyVectorEnv.stub())
    assert isinstance(wrapper, RecordingVectorWrapper)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        wrapper.step(np.zeros(2, np.int64))
    provide = getattr(wrapper, "provide_values", None) or wrapper.provide_intrinsic_values
    with pytest.raises(ValueError, match=r"expected 2 values, got shape \(3,\)"):
        provide(np.zeros(3))
    wrapper.reset(seed=0)
    ends = []
    for t in range(7):
        info = wrapper.step(np.zeros(2, np.int64))[4]
        ends.append(wrapper.info_key in info)
        assert wrapper.rollout_step == (t + 1) % 3
        assert wrapper.last_step_wrapper_time_s > 0
    assert ends == [False, False, True, False, False, True, False]
    next_step = make(ToyVectorEnv.stub(metadata={"autoreset_mode": AutoresetMode.NEXT_STEP}))
    with pytest.raises(ValueError, match="continue_from needs a SAME_STEP autoreset env"):
        next_step.continue_from(np.zeros((2, 3), np.float32))
