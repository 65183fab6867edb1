"""The rollout's traffic between the host (the envs) and the learner's device, per env step.

One step uploads the observations and downloads the actions (and the values ``V(s_t)`` the
wrapper keeps): on a CUDA device the upload is an asynchronous copy from pinned memory and
the download waits for the device once, for both tensors; on the CPU both are views.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["StepTransfer"]


class StepTransfer:
    """Host↔device copies of one env step, with a single synchronisation (the download).

    On CUDA, pinned host buffers for the observations, actions and values are allocated
    once: ``upload`` copies the env's observations into the pinned buffer and from there
    into the rollout buffer with ``non_blocking=True``; ``download`` copies actions and
    values into their pinned buffers without blocking, then waits for the stream once. The
    pinned observation buffer is reused at the next step only after that wait, so the
    asynchronous upload of the step before has finished reading it.
    """

    def __init__(
        self, obs_shape: tuple[int, ...], obs_dtype: torch.dtype, num_envs: int,
        device: torch.device, *, action_shape: tuple[int, ...] = (),
        action_dtype: torch.dtype = torch.long,
    ) -> None:
        self.device = device
        self.pinned = device.type == "cuda"
        self.downloads = 0
        """Device→host copies so far (one per env step; tests count them)."""
        if self.pinned:
            self._obs = torch.empty((num_envs, *obs_shape), dtype=obs_dtype, pin_memory=True)
            self._actions = torch.empty((num_envs, *action_shape), dtype=action_dtype,
                                        pin_memory=True)
            self._values = torch.empty(num_envs, dtype=torch.float32, pin_memory=True)

    def upload(self, obs: np.ndarray, dst: torch.Tensor) -> torch.Tensor:
        """Copies the env's ``obs`` into ``dst`` (a slice of the rollout buffer) and returns
        ``dst``; asynchronous on CUDA."""
        src = torch.from_numpy(obs)
        if self.pinned:
            self._obs.copy_(src)
            src = self._obs
        return dst.copy_(src, non_blocking=self.pinned)

    def download(
        self, actions: torch.Tensor, values: torch.Tensor
    ) -> tuple[np.ndarray, np.ndarray]:
        """``actions`` and float32 ``values`` as numpy arrays, after one wait for the device."""
        self.downloads += 1
        if not self.pinned:
            return actions.numpy(), values.float().numpy()
        self._actions.copy_(actions, non_blocking=True)
        self._values.copy_(values, non_blocking=True)
        torch.cuda.current_stream(self.device).synchronize()
        # Copies: the pinned buffers are overwritten at the next step.
        return self._actions.numpy().copy(), self._values.numpy().copy()
