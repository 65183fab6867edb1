"""Every ``python`` block of the README runs exactly as a newcomer would paste it.

Each snippet runs alone in an empty namespace: nothing is supplied by the test, so an import,
an agent or a buffer the snippet leaves out fails here. The SB3 snippet's 100k steps run
exactly as pasted under ``-m slow``; the default suite runs it with one rollout's budget.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from typing import Any

import numpy as np
import pytest
import torch

from tests.helpers import ROOT, generous


def _snippets() -> list[str]:
    """Every ``python`` block of the README, in order."""
    return re.findall(r"^```python\n(.*?)^```", (ROOT / "README.md").read_text(),
                      flags=re.S | re.M)


def _run(code: str) -> dict[str, Any]:
    """Runs a snippet in a namespace of its own and returns the namespace."""
    namespace: dict[str, Any] = {"__name__": "__main__"}
    exec(compile(code, "<a python block of README.md>", "exec"), namespace)
    return namespace


def test_the_readme_has_the_three_ways_in() -> None:
    snippets = _snippets()
    assert len(snippets) == 3
    assert "PomeVectorWrapper" in snippets[0]
    assert "compute_pome" in snippets[1]
    assert "PomeCallback" in snippets[2]


def test_the_snippets_are_lint_clean() -> None:
    """The project's ruff rules hold for each snippet (no unused import, sorted imports)."""
    ruff = shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed")
    for i, code in enumerate(_snippets()):
        proc = subprocess.run(
            [ruff, "check", "--config", str(ROOT / "pyproject.toml"),
             "--stdin-filename", f"readme_snippet_{i}.py", "-"],
            input=code, capture_output=True, text=True, timeout=generous(120), cwd=ROOT,
        )
        assert proc.returncode == 0, f"snippet {i}:\n{proc.stdout}{proc.stderr}"


def test_the_wrapper_snippet_runs_and_gives_advantages() -> None:
    torch.manual_seed(0)
    namespace = _run(_snippets()[0])
    advantages, returns = namespace["advantages"], namespace["returns"]
    assert np.shape(advantages) == (128, 4) and np.shape(returns) == (128, 4)
    assert np.isfinite(advantages).all() and np.isfinite(returns).all()
    namespace["envs"].close()


def test_the_core_snippet_records_the_true_next_observation() -> None:
    torch.manual_seed(0)
    namespace = _run(_snippets()[1])
    rollout, result = namespace["rollout"], namespace["result"]
    k, n = 128, 4
    assert result.advantages.shape == (k, n) and torch.isfinite(result.advantages).all()
    # The bonus of every sample stays within the clip ±α|δ| (α = 0.1 in the snippet).
    assert (result.bonuses.abs() <= 0.1 * result.td_errors.abs() + 1e-6).all()

    # s_{t+1} is the next step's s_t inside an episode; where one ended (a random CartPole
    # policy ends many in 128 steps) it is the final observation, not the reset one.
    ended = rollout.terminated | rollout.truncated
    assert ended[:-1].sum() >= 4
    same = (rollout.next_obs[:-1] == rollout.obs[1:]).all(dim=-1)
    assert same[~ended[:-1]].all()
    assert not same[ended[:-1]].any()
    # A terminated CartPole state is out of bounds: |x| > 2.4 or |θ| > 12°.
    final = rollout.next_obs[rollout.terminated]
    assert ((final[:, 0].abs() > 2.4) | (final[:, 2].abs() > 0.2095)).all()
    assert not rollout.truncated.any()  # no episode reaches CartPole's 500 steps here
    namespace["envs"].close()


@pytest.mark.usefixtures("sb3_logs_in_tmp_path")
def test_the_sb3_snippet_runs_one_rollout() -> None:
    pytest.importorskip("stable_baselines3")
    code = _snippets()[2].replace("100_000", "256").replace("verbose=1", "verbose=0")
    assert "256" in code
    assert _run(code)["model"].num_timesteps >= 256


@pytest.mark.usefixtures("sb3_logs_in_tmp_path")
@pytest.mark.slow
@pytest.mark.timeout(generous(1800))
def test_the_sb3_snippet_runs_as_pasted() -> None:
    pytest.importorskip("stable_baselines3")
    assert _run(_snippets()[2])["model"].num_timesteps >= 100_000


# ------------------------------------------------------------- the README's SB3 recipe
@pytest.mark.usefixtures("sb3_logs_in_tmp_path")
def test_the_readme_sb3_recipe_prints_pome_metrics(capsys: pytest.CaptureFixture[str]) -> None:
    """The recipe as the README writes it, on a budget of one rollout: SB3's console log
    shows the callback's ``pome/*`` values."""
    pytest.importorskip("stable_baselines3")
    readme = (ROOT / "README.md").read_text()
    section = readme.split("**3. Stable-Baselines3: `PomeCallback`**", 1)[1]
    code = section.split("```python", 1)[1].split("```", 1)[0]
    assert "verbose=1" in code and "model.learn(100_000" in code
    exec(code.replace("model.learn(100_000", "model.learn(64").replace(
        'seed=1,', 'seed=1, n_steps=64, batch_size=64, n_epochs=1,'), {})
    out = capsys.readouterr().out
    assert "pome/" in out and "bonus_abs_mean" in out
