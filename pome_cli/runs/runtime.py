"""The process-wide runtime of a run, in one place: device, precision, threads, signals.

Building a :class:`~pome_cli.learning.learner.PPOTrainer` changes no process-wide setting. The
entry points (``pome run``, ``pome eval``) resolve the device here, set torch's thread count
with :func:`torch_threads` and install the SIGINT/SIGTERM handlers of a :class:`StopFlag`,
each for the duration of a ``with`` block that restores the previous setting.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import signal
import sys
import sysconfig
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

import torch

from pome_cli.runs.errors import UserError

__all__ = [
    "StopFlag",
    "can_compile",
    "cpu_cores",
    "native_bf16",
    "resolve_model_fit",
    "resolve_compile",
    "resolve_device",
    "resolve_precision",
    "torch_threads",
]


def resolve_device(name: str) -> torch.device:
    """``auto`` → CUDA when present, else CPU; a CUDA device that is not there is a
    :class:`UserError` (one line), not a CUDA error at the first tensor."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise UserError(f"unknown device {name!r} (expected auto, cpu, cuda or cuda:N)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"device {name!r} was asked for but no CUDA device is available")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            visible = os.environ.get("CUDA_VISIBLE_DEVICES", "unset")
            raise UserError(f"device {name!r} was asked for but {count} CUDA device(s) are "
                            f"visible (CUDA_VISIBLE_DEVICES={visible})")
    return device


def can_compile(device: torch.device) -> bool:
    """Whether ``torch.compile`` (inductor) can generate code for ``device`` here: on the CPU a
    C++ compiler (``$CXX``, ``g++``, ``c++`` or ``clang++``) and Python's headers, on CUDA
    Triton."""
    if device.type == "cuda":
        return importlib.util.find_spec("triton") is not None
    compilers = [os.environ.get("CXX", ""), "g++", "c++", "clang++"]
    has_compiler = any(name and shutil.which(name) for name in compilers)
    headers = Path(sysconfig.get_paths()["include"]) / "Python.h"
    return has_compiler and headers.is_file()


def resolve_compile(mode: str, device: torch.device) -> str:
    """The ``compile`` mode for ``device``: ``reduce-overhead`` (CUDA graphs) needs CUDA;
    ``auto`` is ``default`` where :func:`can_compile`, else ``none`` (eager).

    ``reduce-overhead`` on another device is refused with one line rather than silently
    compiled without the graphs it asks for.
    """
    if mode == "auto":
        return "default" if can_compile(device) else "none"
    if mode == "reduce-overhead" and device.type != "cuda":
        raise UserError(
            f"compile=reduce-overhead captures CUDA graphs and needs a CUDA device, not "
            f"{device.type}; use compile=default (inductor) or compile=none"
        )
    return mode


def cpu_cores() -> int:
    """The CPU cores this process may run on (its affinity mask: what Ray, taskset or a
    container's cpuset leave it), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def resolve_model_fit(
    mode: str, device: torch.device, *, threads: int, cores: int, conv_model: bool
) -> tuple[str, str | None]:
    """``model_fit`` for this process: ``"inline"``, ``"background"`` or ``"process"``, and a
    one-line notice when the mode asked for would not pay or cannot run here and the fit runs
    inline instead.

    On a CPU a fit beside the learner pays only with a core beside torch's ``threads`` (with
    none it slows the update it runs beside). On a thread (``background``) it pays only for a
    convolutional model (``conv_model``: the grid and frame models, whose kernels release
    Python's GIL for most of the fit); an MLP model's fit is bound by per-operator overhead,
    which holds the GIL, so the two threads take turns, and it pays in a process of its own
    (``process``). Measured on 2 cores (docs/performance.md): MinAtar inline 0.55 × PPO,
    background 0.79 ×, process 0.81 × (background 0.80 × in that run); MuJoCo inline 0.77 ×,
    background 0.65 ×, process 0.93–1.00 × (inline 0.71–0.81 × in those runs); CartPole inline 0.66 ×,
    process 0.70 ×; Atari with 2 threads inline 0.73 ×, background 0.70 ×. ``auto`` is
    ``background`` for a convolutional model and ``process`` for an MLP model where a core is
    free, else ``inline``. A mode asked for that would not pay runs inline with the notice, as does
    ``process`` off the CPU (its worker trains on the CPU) and ``background`` on a device
    other than the CPU and CUDA. ``background`` on CUDA is kept (the fit's kernels queue
    beside the learner's; not measured on a GPU yet).
    """
    if mode == "inline":
        return "inline", None
    fallback = "the dynamics model trains inline"
    if device.type != "cpu":
        if mode == "auto":
            return "inline", None
        if mode == "background" and device.type == "cuda":
            return "background", None
        where = "on the CPU or CUDA" if mode == "background" else "on the CPU"
        return "inline", f"model_fit={mode} runs {where}, not {device.type}: {fallback}"
    if cores <= threads:
        if mode == "auto":
            return "inline", None
        return "inline", (
            f"model_fit={mode} needs a CPU core beside torch's {threads} thread"
            f"{'s' if threads != 1 else ''}, and this process may use {cores}: {fallback}"
        )
    if mode == "auto":
        return ("background" if conv_model else "process"), None
    if mode == "background" and not conv_model:
        return "inline", (
            "model_fit=background does not pay for an MLP dynamics model (its fit is bound by "
            "per-operator overhead, which holds Python's GIL; model_fit=process runs it in a "
            f"process of its own): {fallback}"
        )
    return mode, None


def native_bf16(device: torch.device, cpu_flags: str | None = None) -> bool:
    """Whether ``device`` computes bf16 natively: a CUDA GPU that supports it, or a CPU with
    AMX or AVX-512 BF16 (elsewhere bf16 is emulated and slower than fp32)."""
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if cpu_flags is None:
        try:
            cpu_flags = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    return "amx_bf16" in cpu_flags or "avx512_bf16" in cpu_flags


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` → ``bf16`` where the hardware has native bf16, else ``fp32``."""
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


@contextlib.contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """torch's intra-op thread count set to ``count`` (0: left as it is), restored on exit."""
    previous = torch.get_num_threads()
    if count > 0:
        torch.set_num_threads(count)
    try:
        yield
    finally:
        if torch.get_num_threads() != previous:
            torch.set_num_threads(previous)


class StopFlag:
    """Set by SIGINT/SIGTERM while installed; the learner checks it between env steps and at
    the end of each iteration.

    ``with StopFlag() as stop:`` installs the handlers for the block and restores the
    previous ones after it. ``notice``: a line printed to stderr at the first signal, at once
    (``pome run`` says there that the run stops after its current iteration and saves). With
    ``second_sigint_stops_now``, a second SIGINT (Ctrl-C) while stopping raises
    :class:`KeyboardInterrupt` at once: the run ends without saving, its last checkpoint
    stays.
    """

    def __init__(
        self,
        *,
        notice: str | None = None,
        second_sigint_stops_now: bool = False,
        stream: TextIO | None = None,
    ) -> None:
        self.signum: int | None = None
        self.notice = notice
        self.second_sigint_stops_now = second_sigint_stops_now
        self._stream = stream
        self._previous: dict[int, Any] = {}

    def __bool__(self) -> bool:
        return self.signum is not None

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            if self.second_sigint_stops_now and signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.signum = signum
        if self.notice is not None:
            stream = self._stream if self._stream is not None else sys.stderr
            name = signal.Signals(signum).name
            print(f"\n{name}: {self.notice}", file=stream, flush=True)

    def install(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def uninstall(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def __enter__(self) -> StopFlag:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.uninstall()
