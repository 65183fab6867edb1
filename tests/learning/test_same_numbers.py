"""Eight iterations per env family give the numbers of the commit that
``tests/data/same_numbers/reference.json`` names, run beside them on the same machine (every
non-timing ``metrics.csv`` column, exactly): the speed-ups and refactors that claim the
algorithm's numbers keep them. Each family runs with the dynamics model fitted inline and in its
own process, and the convolutional families on its own thread too (``model_fit``), all against
the reference's inline run; MuJoCo in eager mode and, under ``-m slow``, compiled as its preset
says (``compile: auto``). The default suite runs one case per family and CartPole's process fit;
the others are under ``-m slow``."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from pome_cli.runs.runtime import cpu_cores
from tests.helpers import ROOT
from tests.same_numbers import Reference, Run, Unavailable, differences

EAGER = ("compile=none",)


def case(family: str, model_fit: str, *overrides: str, slow: bool = False) -> object:
    """A case: ``family``'s run with ``model_fit`` against the reference's inline run, both
    with ``overrides``."""
    name = "-".join([family, model_fit, *(["eager"] if overrides == EAGER else [])])
    return pytest.param(family, model_fit, overrides, id=name,
                        marks=[pytest.mark.slow] if slow else [])


CASES = [
    case("cartpole", "inline"),
    case("cartpole", "process"),  # auto's choice for the MLP models with a second core
    case("minatar", "background"),  # auto's choice for the convolutional models
    case("atari", "inline"),
    case("mujoco", "inline", *EAGER),
    case("minatar", "inline", slow=True),
    case("minatar", "process", slow=True),
    case("atari", "background", slow=True),
    case("atari", "process", slow=True),
    case("mujoco", "process", *EAGER, slow=True),
    case("mujoco", "inline", slow=True),  # compiled where a C++ compiler is found
]


@pytest.fixture(scope="session")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Reference]:
    """The reference runs, each started once, beside the first case that needs it."""
    runs = Reference(tmp_path_factory.mktemp("same_numbers"))
    try:
        yield runs
    finally:
        runs.close()


@pytest.mark.parametrize(("family", "model_fit", "overrides"), CASES)
def test_eight_iterations_give_the_reference_numbers(
    family: str, model_fit: str, overrides: tuple[str, ...], reference: Reference,
    tmp_path: Path,
) -> None:
    if model_fit != "inline" and cpu_cores() < 2:
        pytest.skip(f"model_fit={model_fit} needs a core beside the run's torch thread")
    try:
        reference.start(family, *overrides)
    except Unavailable as exc:
        pytest.skip(f"no reference code: {exc}")
    rows, printed = Run(ROOT, family, tmp_path / "run", f"model_fit={model_fit}",
                        *overrides).result()
    assert "model_fit=" not in printed  # no notice: the fit ran as asked
    assert ("model fit in " in printed) == (model_fit != "inline")
    assert len(rows) == 8
    diff = differences(rows, reference.rows(family, *overrides))
    assert not diff, f"{len(diff)} values differ from the reference's, first:\n" + "\n".join(
        diff[:10])
