"""Eight iterations per env family reproduce the frozen metrics.csv exactly (every non-timing
column): the speed-ups and refactors that claim the algorithm's numbers keep them. Each family
runs with the dynamics model fitted inline and in its own process, and the convolutional
families on its own thread too (``model_fit``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pome_cli.runs.runtime import cpu_cores
from tests.same_numbers import RUNS, environment, frozen, run

CONV = ("atari", "minatar")
"""The families with a convolutional dynamics model (``auto`` fits it on a thread)."""

CASES = [
    *((family, "inline") for family in sorted(RUNS)),
    # on a thread only the convolutional models (else the learner fits inline: see
    # tests/wrappers/test_background_fit.py for the MLP model's fit on a thread)
    ("atari", "background"),
    ("minatar", "background"),
    # in a process: the MLP families (auto's choice there) by default, the others with -m slow
    *(pytest.param(family, "process", marks=[pytest.mark.slow] if family in CONV else [])
      for family in sorted(RUNS)),
]


@pytest.mark.parametrize(("family", "model_fit"), CASES)
def test_eight_iterations_give_the_frozen_numbers(
    family: str, model_fit: str, tmp_path: Path
) -> None:
    reference = frozen(family)
    here = environment()
    differs = {k: (v, here.get(k)) for k, v in reference["environment"].items() if here.get(k) != v}
    if differs:
        pytest.skip(f"frozen in another environment {differs} (frozen, here): regenerate with "
                    "python -m tests.same_numbers on the old code")
    assert reference["args"] == list(RUNS[family])
    if model_fit != "inline" and cpu_cores() < 2:
        pytest.skip(f"model_fit={model_fit} needs a core beside the run's torch thread")
    rows, printed = run(family, tmp_path / "run", f"model_fit={model_fit}")
    assert "model_fit=" not in printed  # no notice: the fit ran as asked
    assert ("model fit in " in printed) == (model_fit != "inline")
    assert len(rows) == 8
    for got, want in zip(rows, reference["rows"], strict=True):
        assert got == want, {k: (got[k], want[k]) for k in want if got.get(k) != want[k]}
