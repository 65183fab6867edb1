"""Preparing frames for a convolution in one copy."""

from __future__ import annotations

import torch


def convolution_input(x: torch.Tensor, memory_format: torch.memory_format) -> torch.Tensor:
    """``x`` as the next convolution computes with it, converted and laid out in one copy.

    The dtype is the autocast dtype when autocast is on for ``x``'s device (the convolution
    would cast its input to it anyway: the same numbers, one pass over the frames fewer), and
    float32 otherwise; the layout is ``memory_format``.
    """
    device_type = x.device.type
    if torch.is_autocast_enabled(device_type):
        dtype = torch.get_autocast_dtype(device_type)
    else:
        dtype = torch.float32
    return x.to(dtype=dtype, memory_format=memory_format)
