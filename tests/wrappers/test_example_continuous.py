"""The continuous PPO example (examples/ppo_continuous_with_pome.py): it runs on Pendulum, it
imports nothing from ``pome_cli``, and it hands the wrapper the clipped action while PPO keeps
the sampled one."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.helpers import (
    EXAMPLE_FINAL,
    ROOT,
    generous,
    load_script,
    run_example,
    spy_compute_pome,
)
from tests.wrappers.test_wrappers_standalone import imported_modules

EXAMPLE = ROOT / "examples" / "ppo_continuous_with_pome.py"
FINAL = re.compile(EXAMPLE_FINAL + r" seconds=(?P<seconds>\S+)$", re.MULTILINE)
# Pendulum-v1: episodes are truncated at exactly 200 steps; a step costs at most
# θ² + 0.1 θ̇² + 0.001 u² = π² + 0.1·8² + 0.001·2² ≈ 16.27; actions lie in [-2, 2].
EPISODE_STEPS = 200
MIN_RETURN = -(np.pi**2 + 0.1 * 8**2 + 0.001 * 2**2) * EPISODE_STEPS
MAX_TORQUE = 2.0
# A tiny budget: 2 iterations of 4 envs x 128 steps, each Pendulum episode ends at step 200.
TINY = ("--total-timesteps", "1024", "--num-steps", "128", "--seed", "1")


def test_continuous_example_script_runs_on_pendulum() -> None:
    match, progress = run_example(
        EXAMPLE, FINAL, *TINY, "--print-every", "1", timeout=generous(120)
    )
    assert match["target"] == "pome" and int(match["steps"]) == 1024
    # 256 steps per env: one finished (truncated) episode per env.
    assert int(match["episodes"]) == 4
    assert MIN_RETURN <= float(match["mean"]) <= 0.0, match.group(0)
    assert [int(m["steps"]) for m in progress] == [512, 1024]
    assert [int(m["episodes"]) for m in progress] == [0, 4]
    for m in progress:
        assert np.isfinite(float(m["model_loss"])) and float(m["median"]) >= 0, m.group(0)
    # α is annealed linearly over the 2 iterations from 0.1.
    assert [float(m["alpha"]) for m in progress] == pytest.approx([0.1, 0.05], abs=6e-4)


STANDALONE_SCRIPT = """
import importlib.util
import json
import sys

spec = importlib.util.spec_from_file_location("example", "ppo_continuous_with_pome.py")
example = importlib.util.module_from_spec(spec)
sys.modules["example"] = example
spec.loader.exec_module(example)
returns = example.train(example.parse_args(sys.argv[1:]))
import wrappers
print(json.dumps({
    "file": wrappers.__file__,
    "episodes": len(returns),
    "pome_cli_modules": sorted(m for m in sys.modules if m.split(".")[0] == "pome_cli"),
}))
"""


def test_continuous_example_imports_nothing_from_pome_cli(tmp_path: Path) -> None:
    # No import statement of the file names pome_cli ...
    source = EXAMPLE.read_text(encoding="utf-8")
    offending = [m for m in imported_modules(source) if "pome_cli" in m]
    assert not offending, f"{EXAMPLE.name} imports {offending}"
    for line in source.splitlines():
        stripped = line.strip()
        if stripped.startswith(("import ", "from ")):
            assert "pome_cli" not in stripped, line
    assert {"wrappers", "wrappers.PomeVectorWrapper"} <= set(imported_modules(source))

    # ... and a copy of it next to a copy of wrappers/ trains without loading pome_cli.
    shutil.copytree(
        ROOT / "wrappers", tmp_path / "wrappers", ignore=shutil.ignore_patterns("__pycache__")
    )
    shutil.copy(EXAMPLE, tmp_path / EXAMPLE.name)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PYTHONPATH"] = str(tmp_path)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    proc = subprocess.run(
        [sys.executable, "-c", STANDALONE_SCRIPT, "--total-timesteps", "256", "--num-steps", "64"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=generous(120),
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert FINAL.search(proc.stdout) is not None, proc.stdout[-2000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(report["file"]).resolve().is_relative_to(tmp_path.resolve())
    assert report["episodes"] == 0  # 64 steps per env: no Pendulum episode ends
    assert report["pome_cli_modules"] == []


def test_wrapper_records_clipped_actions_ppo_keeps_sampled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The env and the wrapper's rollout get ``clip(a, low, high)``; the example's buffer and
    its PPO update (the ratio) use the sampled, unclipped ``a``."""
    example = load_script(EXAMPLE, "ppo_continuous_with_pome")
    events: list[tuple[str, np.ndarray]] = []  # ("sample" | "update", actions) in call order

    class RecordingAgent(example.Agent):  # type: ignore[name-defined, misc]
        def get_action_and_value(
            self, x: torch.Tensor, action: torch.Tensor | None = None
        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
            out = super().get_action_and_value(x, action)
            kind = "sample" if action is None else "update"
            events.append((kind, out[0].detach().numpy().copy()))
            return out

    rollouts: list[np.ndarray] = spy_compute_pome(
        monkeypatch, lambda rollout, kw: rollout.actions.detach().cpu().numpy().copy())
    monkeypatch.setattr(example, "Agent", RecordingAgent)
    epochs, num_steps, num_envs = 2, 64, 4
    args = example.parse_args(
        [
            "--total-timesteps", "512", "--num-steps", str(num_steps),
            "--num-envs", str(num_envs), "--update-epochs", str(epochs), "--seed", "2",
        ]
    )
    example.train(args)

    # Two iterations, each: num_steps sampling calls, then the update's minibatch calls.
    kinds = [kind for kind, _ in events]
    per_iter = num_steps + epochs * args.num_minibatches
    assert len(kinds) == 2 * per_iter and len(rollouts) == 2
    for it in range(2):
        block = events[it * per_iter: (it + 1) * per_iter]
        assert [kind for kind, _ in block] == ["sample"] * num_steps + ["update"] * (
            per_iter - num_steps
        )
        sampled = np.stack([a for _, a in block[:num_steps]])  # (steps, envs, 1)
        recorded = rollouts[it]
        assert sampled.shape == recorded.shape == (num_steps, num_envs, 1)

        # The wrapper (and so its dynamics model) saw the executed, clipped action ...
        assert recorded.dtype == np.float32
        assert np.all((recorded >= -MAX_TORQUE) & (recorded <= MAX_TORQUE))
        np.testing.assert_array_equal(recorded, np.clip(sampled, -MAX_TORQUE, MAX_TORQUE))
        # ... while the sampled action left the bounds at some steps (std = 1 at the start).
        outside = np.abs(sampled) > MAX_TORQUE
        assert outside.any() and not outside.all()

        # The update scores the sampled actions: every epoch passes over each one once.
        updated = np.concatenate([a for _, a in block[num_steps:]])
        np.testing.assert_array_equal(
            np.sort(updated.ravel()), np.sort(np.tile(sampled.ravel(), epochs))
        )
