"""Helpers shared by the tests: run the ``pome`` command in a subprocess or in this process, and
import or run the example scripts."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

TIMEOUT_SCALE = float(os.environ.get("POME_TEST_TIMEOUT_SCALE", "5"))
"""How many times its quiet-machine limit a hang guard waits (``POME_TEST_TIMEOUT_SCALE``)."""


def generous(seconds: float) -> float:
    """A hang guard's limit: ``seconds`` (what the step needs on a quiet 2-core machine, with
    room) times :data:`TIMEOUT_SCALE`, so that a loaded or starved machine fails no test.

    A timeout in a test guards against a hang, never a speed: every subprocess, ``communicate``
    and ``pytest.mark.timeout`` limit in the suite goes through here (tested).
    """
    return seconds * TIMEOUT_SCALE


def run_pome(
    *args: str,
    timeout: float = 240,
    env: dict[str, str] | None = None,
    unset: tuple[str, ...] = (),
    cwd: Path | None = None,
) -> subprocess.CompletedProcess[str]:
    """Runs ``python -m pome_cli ARGS`` and returns the finished process (text output);
    ``timeout``: the quiet-machine limit, scaled by :func:`generous`."""
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    for name in unset:
        full_env.pop(name, None)
    return subprocess.run(
        [sys.executable, "-m", "pome_cli", *args],
        capture_output=True,
        text=True,
        timeout=generous(timeout),
        env=full_env,
        cwd=cwd,
    )


def pome_in_process(*args: str) -> tuple[int, str, str]:
    """Runs ``pome ARGS`` in this process (sharing its Ray, if any): (code, stdout, stderr)."""
    from pome_cli.cli.app import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        else:
            code = 0
    return code, out.getvalue(), err.getvalue()


def spy_compute_pome(monkeypatch: Any, record: Callable[[Any, dict[str, Any]], Any]) -> list[Any]:
    """Patches the wrapper's :func:`~wrappers.compute_pome` (through ``monkeypatch``) so that
    each call first appends ``record(rollout, kwargs)`` to the returned list, then computes as
    before."""
    from wrappers import pome_wrapper

    real = pome_wrapper.compute_pome
    calls: list[Any] = []

    def spy(rollout: Any, **kwargs: Any) -> Any:
        calls.append(record(rollout, kwargs))
        return real(rollout, **kwargs)

    monkeypatch.setattr(pome_wrapper, "compute_pome", spy)
    return calls


def clone_rollout(rollout: Any) -> Any:
    """A copy of a :class:`~wrappers.Rollout` whose tensors are clones."""
    import dataclasses

    return type(rollout)(**{
        f.name: None if getattr(rollout, f.name) is None else getattr(rollout, f.name).clone()
        for f in dataclasses.fields(rollout)
    })


def wrapper_call_state(wrapper: Any) -> Callable[[Any, dict[str, Any]], tuple[Any, ...]]:
    """A ``record`` for :func:`spy_compute_pome`: what ``wrapper`` passed to compute_pome (the
    rollout, the model) and its model trainer's state, copied."""
    import copy

    def record(rollout: Any, kwargs: dict[str, Any]) -> tuple[Any, ...]:
        trainer = wrapper.trainer
        return (clone_rollout(rollout), copy.deepcopy(kwargs["dynamics_model"]),
                None if trainer is None else copy.deepcopy(trainer.state_dict()))

    return record


EXAMPLE_FINAL = (
    r"^final: target=(?P<target>\w+) global_step=(?P<steps>\d+) episodes=(?P<episodes>\d+) "
    r"mean_last_20=(?P<mean>\S+)"
)
"""The start of the PPO example scripts' final summary line, as a regex pattern."""

EXAMPLE_PROGRESS = re.compile(
    r"^global_step=(?P<steps>\d+) episodes=(?P<episodes>\d+) mean_return_20=(?P<mean>\S+) "
    r"SPS=\d+ approx_kl=\S+ clipfrac=\S+ model_loss=(?P<model_loss>\S+) "
    r"discrepancy_median=(?P<median>\S+) alpha=(?P<alpha>\S+)$",
    re.MULTILINE,
)
"""A progress line of the PPO example scripts."""


def load_script(path: Path, name: str) -> ModuleType:
    """Imports the script at ``path`` as the module ``name``, registered in ``sys.modules``."""
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def run_example(
    script: Path, final: re.Pattern[str], *flags: str, timeout: float
) -> tuple[re.Match[str], list[re.Match[str]]]:
    """Runs an example script that must exit 0; returns its ``final`` and progress line matches."""
    proc = subprocess.run(
        [sys.executable, str(script), *flags],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    match = final.search(proc.stdout)
    assert match is not None, proc.stdout[-2000:]
    return match, list(EXAMPLE_PROGRESS.finditer(proc.stdout))
