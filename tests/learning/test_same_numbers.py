"""Eight iterations per env family reproduce the frozen metrics.csv exactly (every non-timing
column): the speed-ups and refactors that claim the algorithm's numbers keep them. Each family
runs with the dynamics model fitted inline and on its own thread (``model_fit``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.same_numbers import RUNS, environment, frozen, run


@pytest.mark.parametrize("model_fit", ["inline", "background"])
@pytest.mark.parametrize("family", sorted(RUNS))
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
    rows = run(family, tmp_path / "run", f"model_fit={model_fit}")
    assert len(rows) == 8
    for got, want in zip(rows, reference["rows"], strict=True):
        assert got == want, {k: (got[k], want[k]) for k in want if got.get(k) != want[k]}
