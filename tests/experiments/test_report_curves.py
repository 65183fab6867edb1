"""``pome report``'s curves: the learning curves' band over seeds (a percentile bootstrap,
checked against hand-computed cases) and what the plots say it is; the IQM curve of a task
without fixed references, which stays within [0, 1]; the plots' task counts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pome_cli.experiments.report import build_report, find_runs
from pome_cli.experiments.report import intervals as iv
from pome_cli.experiments.report.plots import (
    CURVE_BAND_LABEL,
    plot_curves,
    plot_iqm_curve,
    plot_profile,
)
from pome_cli.experiments.report.statistics import build_cells, seed_band
from pome_cli.runs import config as config_mod
from pome_cli.runs.metrics import METRIC_COLUMNS

Figure = pytest.importorskip("matplotlib.figure").Figure

REPS = 2000
"""Replications of the hand-computed cases: enough for their quantiles to be exact."""


@pytest.fixture
def figure() -> Any:
    """matplotlib's ``Figure``, each one made kept in the class's ``made`` (to read what was
    drawn); a new class, with an empty list, per test."""
    made: list[Any] = []

    class RecordingFigure(Figure):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            made.append(self)

    RecordingFigure.made = made  # type: ignore[attr-defined]
    return RecordingFigure


def make_run(root: Path, preset: str, env: str, seed: int, scores: list[float], *,
             steps: int = 4096) -> Path:
    """A finished run directory as ``pome run`` leaves it, its games evenly over ``steps``."""
    path = root / preset / env / f"seed{seed}"
    (path / "checkpoints").mkdir(parents=True)
    cfg = config_mod.resolve(preset, [], {"env.id": env, "seed": seed})
    (path / "config.yaml").write_text(config_mod.to_yaml(cfg))
    ep_steps = np.linspace(1, steps, len(scores)).astype(int)
    (path / "episodes.csv").write_text("\n".join(
        ["global_step,score,length"]
        + [f"{g},{s!r},10" for g, s in zip(ep_steps, scores, strict=True)]) + "\n")
    rows = [",".join(METRIC_COLUMNS)] + [
        ",".join([str(g), str(i + 1)] + ["nan"] * (len(METRIC_COLUMNS) - 2))
        for i, g in enumerate(range(1024, steps + 1, 1024))]
    (path / "metrics.csv").write_text("\n".join(rows) + "\n")
    (path / "checkpoints" / "final.pt").write_bytes(b"")
    return path


# --------------------------------------------------------------- the band over seeds
def test_the_band_over_seeds_is_the_percentile_bootstrap_of_hand_computed_cases() -> None:
    """The resampled means of few seeds take few values, with probabilities counted by hand;
    the band is their 2.5 % and 97.5 % quantiles.

    * 2, 4: means 2, 3, 4 with P ¼, ½, ¼: the band is [2, 4].
    * 0, 0, 3: 3·(number of 3s drawn)/3, P(mean 0) = 8/27, P(mean 3) = 1/27 = 3.7 %: [0, 3].
    * 0, 0, 0, 10: 2.5·k, k ~ Bin(4, ¼): P(k ≤ 2) = 243/256 = 94.9 %, P(k ≤ 3) = 255/256:
      the 97.5 % quantile is 7.5, not the largest value 10: [0, 7.5].
    * 5, 5: [5, 5]; one seed with a value: its mean, no band; none: nothing.
    """
    nan = np.nan
    curves = np.array([
        [2.0, 0.0, 0.0, 5.0, 7.0, nan],
        [4.0, 0.0, 0.0, 5.0, nan, nan],
        [nan, 3.0, 0.0, nan, nan, nan],
        [nan, nan, 10.0, nan, nan, nan],
    ])
    mean, lo, hi = seed_band(curves, REPS, seed=0)
    np.testing.assert_allclose(mean, [3.0, 1.0, 2.5, 5.0, 7.0, nan])
    np.testing.assert_allclose(lo, [2.0, 0.0, 0.0, 5.0, nan, nan])
    np.testing.assert_allclose(hi, [4.0, 3.0, 7.5, 5.0, nan, nan])
    # The generator is the band's own: NumPy's global one does not change it.
    np.random.seed(123)
    again = seed_band(curves, REPS, seed=0)
    for a, b in zip((mean, lo, hi), again, strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_learning_curves_shade_the_bootstrap_band_and_say_so(tmp_path: Path,
                                                                figure: Any) -> None:
    """Four seeds score 0, 0, 0 and 10 in every game: at every step the mean is 2.5 and the
    band [0, 7.5] (mean ± s.e. would be [0, 5])."""
    for seed, score in zip((1, 2, 3, 4), (0.0, 0.0, 0.0, 10.0), strict=True):
        make_run(tmp_path, "cartpole-ppo", "CartPole-v1", seed, [score] * 20)
    runs, order = find_runs(tmp_path)
    cells = build_cells(runs, order, {})
    assert plot_curves(figure, cells, "CartPole-v1", tmp_path / "curves.png", reps=REPS, seed=0)
    (fig,) = figure.made
    (ax,) = fig.axes
    (band,) = ax.collections
    ys = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
    assert (ys.min(), ys.max()) == (0.0, 7.5)
    np.testing.assert_allclose(ax.lines[0].get_ydata(), 2.5)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["cartpole-ppo (4 seeds)", CURVE_BAND_LABEL]
    assert "95 % CI over seeds" in CURVE_BAND_LABEL
    assert "95 % bootstrap CI" in ax.get_title() and "s.e." not in ax.get_title()
    assert (tmp_path / "curves.png").stat().st_size > 0


# ------------------------------------------------------------------ the IQM curve
def small_sweep(root: Path) -> None:
    """A small CartPole sweep (no reference scores): every run starts at 10 and ends close to
    the others (final scores 480 and 500 per preset), so min-max over the final scores would
    put the start at (10 − 480)/20 = −23.5."""
    for preset, finals in (("cartpole-ppo", (480.0, 490.0)), ("cartpole-pome", (485.0, 500.0))):
        for seed, final in enumerate(finals, start=1):
            make_run(root, preset, "CartPole-v1", seed, [10.0] * 100 + [final] * 100,
                     steps=8192)


def test_the_iqm_curve_of_a_task_without_references_stays_within_0_and_1(
        tmp_path: Path, figure: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("rliable")
    monkeypatch.setattr(iv, "BOOTSTRAP_REPS", 100)
    small_sweep(tmp_path)
    intervals = build_report(tmp_path).intervals
    assert intervals is not None and intervals.tasks == ("CartPole-v1",)
    final_map = intervals.normalizations["CartPole-v1"]
    assert (final_map.rule, final_map.zero, final_map.one) == ("worst-best", 480.0, 500.0)
    curve_map = intervals.curve_normalizations["CartPole-v1"]
    assert (curve_map.rule, curve_map.zero, curve_map.one) == ("worst-best", 10.0, 500.0)
    assert intervals.widened_tasks == ["CartPole-v1"]
    assert set(intervals.curve) == {"cartpole-ppo", "cartpole-pome"}
    for band in intervals.curve.values():
        for values in (band.y, band.lo, band.hi):
            assert np.all((values >= 0.0) & (values <= 1.0)), values
        assert band.y[0] == 0.0  # every run at 10 on the first games
    # The aggregates keep the final scores' map: ppo's IQM of (0, 0.5) is their mean.
    iqm = next(a for a in intervals.aggregates if a.preset == "cartpole-ppo"
               and a.metric == "IQM")
    assert iqm.estimate.point == pytest.approx(0.25)
    # The plots count one task as one, and the IQM curve says why its range is its own.
    assert plot_iqm_curve(figure, intervals, tmp_path / "iqm.png")
    assert plot_profile(figure, intervals, tmp_path / "profile.png")
    iqm_title, profile_title = (f.axes[0].get_title() for f in figure.made)
    assert iqm_title.startswith("IQM over 1 task (") and "1 tasks" not in iqm_title
    assert "CartPole-v1: no fixed reference, so normalised to the range of the curves" \
        in iqm_title
    assert profile_title.startswith("Performance profile over 1 task (")


def test_a_task_with_fixed_references_keeps_its_map_on_the_curve(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """MinAtar Breakout has a random score and an upper reference: its curve is normalised by
    them, whatever the curve's range (so the curve may leave [0, 1])."""
    pytest.importorskip("rliable")
    monkeypatch.setattr(iv, "BOOTSTRAP_REPS", 100)
    for preset in ("minatar-ppo", "minatar-pome"):
        for seed in (1, 2):
            path = make_run(tmp_path, preset, "MinAtar-Breakout", seed, [0.0] * 50 + [5.0] * 50,
                            steps=8192)
            cfg = config_mod.resolve(preset, [], {"env.id": "MinAtar/Breakout-v1",
                                                  "seed": seed})
            (path / "config.yaml").write_text(config_mod.to_yaml(cfg))
    intervals = build_report(tmp_path).intervals
    assert intervals is not None and intervals.tasks == ("MinAtar-Breakout",)
    fixed = intervals.normalizations["MinAtar-Breakout"]
    assert fixed.rule == "random-upper"
    assert intervals.curve_normalizations["MinAtar-Breakout"] == fixed
    assert intervals.widened_tasks == []
    first = next(iter(intervals.curve.values())).y[0]
    assert first == pytest.approx(float(fixed(0.0)))
    assert first < 0.0  # below the random score: kept as it is
