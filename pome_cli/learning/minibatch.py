"""Gathering the PPO update's minibatches into tensors allocated once.

A minibatch is a random subset of the rollout's samples. ``rollout[index]`` (advanced
indexing) allocates a new tensor for every minibatch and, for frames, is followed by the
conversion to the convolution's dtype: another new tensor. Here each minibatch is copied with
``torch.index_select(..., out=)`` into buffers allocated at the first minibatch and kept, and
frames are converted into a kept float buffer of the same layout (channels-last when the
rollout stores them so): the same numbers, without a fresh allocation per minibatch, and
fixed input addresses for a compiled (CUDA-graph) update.
"""

from __future__ import annotations

import torch

__all__ = ["MinibatchGather"]


class MinibatchGather:
    """Copies the rows ``index`` of each flat rollout tensor into a buffer of its own.

    ``frame_dtype``: the dtype the agent's first convolution computes in (float32, or the
    autocast dtype); a ``uint8`` source of rank 4 (frames ``(B, C, H, W)``) is handed out
    converted to it, in its own layout. ``None``: every source is handed out as gathered.
    """

    def __init__(self, frame_dtype: torch.dtype | None = torch.float32) -> None:
        self.frame_dtype = frame_dtype
        self._buffers: dict[str, torch.Tensor] = {}

    def _buffer(self, name: str, like: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        buf = self._buffers.get(name)
        if (buf is None or buf.shape != like.shape or buf.dtype != dtype
                or buf.device != like.device or buf.stride() != like.stride()):
            buf = self._buffers[name] = torch.empty_like(like, dtype=dtype)
        return buf

    def __call__(
        self, sources: dict[str, torch.Tensor], index: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """``{name: sources[name][index]}``, in the kept buffers (valid until the next call)."""
        out: dict[str, torch.Tensor] = {}
        for name, src in sources.items():
            # ``src[:n]`` has the layout (strides) that the gathered rows keep.
            like = src[: index.numel()]
            rows = torch.index_select(src, 0, index, out=self._buffer(name, like, src.dtype))
            if self.frame_dtype is not None and src.dtype == torch.uint8 and src.dim() == 4:
                rows = self._buffer(name + "/converted", like, self.frame_dtype).copy_(rows)
            out[name] = rows
        return out
