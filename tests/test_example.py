"""The PPO example (examples/ppo_with_pome.py) runs, and with its defaults learns CartPole."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "ppo_with_pome.py"
FINAL = re.compile(
    r"^final: target=(?P<target>\w+) global_step=(?P<steps>\d+) episodes=(?P<episodes>\d+) "
    r"mean_last_20=(?P<mean>\S+)",
    re.MULTILINE,
)


def run_example(*flags: str, timeout: float) -> re.Match[str]:
    """Runs the example as a script; returns the match of its final summary line."""
    proc = subprocess.run(
        [sys.executable, str(EXAMPLE), *flags],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    match = FINAL.search(proc.stdout)
    assert match is not None, proc.stdout[-2000:]
    return match


def load_example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ppo_with_pome", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_example_script_runs() -> None:
    match = run_example(
        "--total-timesteps", "4096", "--seed", "1", "--print-every", "2", timeout=120
    )
    assert match["target"] == "pome"
    assert int(match["steps"]) == 4096
    assert int(match["episodes"]) > 0
    assert float(match["mean"]) > 0


@pytest.mark.parametrize("target", ["pome", "model_free", "model_based"])
def test_train_is_importable(target: str) -> None:
    example = load_example()
    args = example.parse_args(
        ["--total-timesteps", "1024", "--target", target, "--no-anneal-alpha", "--seed", "3"]
    )
    assert args.target == target and args.anneal_alpha is False
    returns = example.train(args)
    assert isinstance(returns, list) and returns
    assert all(isinstance(r, float) and r >= 1.0 for r in returns)
    # CartPole pays 1 per step: the episodes' lengths add up to at most the steps taken
    assert sum(returns) <= 1024


def test_cli_rejects_unknown_target() -> None:
    example = load_example()
    with pytest.raises(SystemExit):
        example.parse_args(["--target", "gae"])


@pytest.mark.slow
@pytest.mark.parametrize("target", ["pome", "model_free"])
def test_example_learns_cartpole(target: str) -> None:
    # Default hyperparameters, 150k steps (~40 s alone on a 2-core Xeon, ~110 s when the
    # cores are shared). Seeds 1-5 ended at 371-500 with pome and seeds 1-4 at 391-500 with
    # model_free; a random policy gets ~22 and CartPole-v0's "solved" bar is 195.
    match = run_example(
        "--target", target, "--seed", "1", "--total-timesteps", "150000", timeout=600
    )
    assert int(match["steps"]) >= 149_000
    assert float(match["mean"]) >= 300.0, match.group(0)
