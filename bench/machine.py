"""What machine a benchmark ran on: CPU model, cores, torch build and threads, GPU."""

from __future__ import annotations

import os
import platform
from typing import Any

from pome_cli.runs.provenance import cpu_model

__all__ = ["cpu_model", "machine_info"]


def machine_info(device: str = "cpu") -> dict[str, Any]:
    """CPU, cores, torch version and threads, oneDNN, GPU (if any), device, Python."""
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "onednn": torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled,
        "gpu": gpu,
        "device": device,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
