"""``pome report --compare X:Y``: P(X > Y) of two chosen presets besides each preset's over
its env's baseline, against a hand count, in report.md; a malformed pair or an unknown preset
refused in one line, with nothing written. ``--presets``: the report of the chosen presets
only, its aggregates on the tasks they share."""

from __future__ import annotations

from pathlib import Path

import pytest

from pome_cli.experiments.report import build_report
from pome_cli.experiments.report import intervals as iv
from tests.experiments.test_report_metric import make_run
from tests.helpers import pome_in_process


@pytest.fixture(autouse=True)
def few_reps(monkeypatch) -> None:
    monkeypatch.setattr(iv, "BOOTSTRAP_REPS", 50)


@pytest.fixture
def runs(tmp_path) -> Path:
    """One task; a seed's games score 10 + seed + i for rows i = 0…3, so its final score is
    11.5 + seed: PPO 12.5 and 13.5 (seeds 1, 2), POME 12.5, 13.5 and 14.5 (seeds 1–3)."""
    root = tmp_path / "runs"
    for preset, seeds in (("cartpole-ppo", (1, 2)), ("cartpole-pome", (1, 2, 3))):
        for seed in seeds:
            make_run(root, preset, "CartPole-v1", seed, {"losses/entropy": [0.5] * 4})
    return root


def test_a_chosen_pair_is_estimated_besides_the_baseline(runs) -> None:
    report = build_report(runs, compare=["cartpole-ppo:cartpole-pome"])
    assert report.intervals is not None
    got = {(i.preset, i.baseline): i.estimate.point for i in report.intervals.improvements}
    # POME over PPO, the 6 pairs of runs: 12.5 ties 12.5 (½) and loses to 13.5; 13.5 beats
    # 12.5 and ties 13.5; 14.5 beats both: 4 of 6. PPO over POME: the other 2 of 6.
    assert got == {("cartpole-pome", "cartpole-ppo"): pytest.approx(4 / 6),
                   ("cartpole-ppo", "cartpole-pome"): pytest.approx(2 / 6)}
    assert build_report(runs).intervals.improvements[0].baseline == "cartpole-ppo"
    assert len(build_report(runs).intervals.improvements) == 1  # no pair asked for: none added


def test_the_pair_is_in_report_md(runs, tmp_path) -> None:
    out = tmp_path / "report"
    code, _, err = pome_in_process("report", str(runs), "--out", str(out),
                                   "--compare", "cartpole-ppo:cartpole-pome")
    assert code == 0, err
    md = (out / "report.md").read_text()
    assert "| cartpole-ppo | cartpole-pome | 0.333 |" in md
    assert "| cartpole-pome | cartpole-ppo | 0.667 |" in md


@pytest.mark.parametrize(("pair", "expected"), [
    ("cartpole-pome", "--compare 'cartpole-pome': expected X:Y"),
    ("cartpole-pome:", "--compare 'cartpole-pome:': expected X:Y"),
    ("cartpole-pome:mujoco-ppo", "--compare cartpole-pome:mujoco-ppo: no run of mujoco-ppo "
                                 "in the report; its presets are cartpole-ppo, cartpole-pome"),
    ("cartpole-pome:cartpole-pome", "--compare cartpole-pome:cartpole-pome: X and Y are the "
                                    "same preset"),
])
def test_a_bad_pair_is_one_line_and_nothing_written(runs, tmp_path, pair, expected) -> None:
    out = tmp_path / "report"
    code, _, err = pome_in_process("report", str(runs), "--out", str(out), "--compare", pair)
    (line,) = err.strip().splitlines()
    assert code == 2 and line.startswith("error: " + expected), line
    assert not out.exists()


def test_presets_keeps_the_chosen_ones(runs, tmp_path) -> None:
    """A third preset with a run on a second task only: the aggregates span the one task
    every preset has, unless it is left out with ``presets``."""
    # The third preset, a variant named by its folder; final scores 11.5 + seed spread.
    clean = make_run(tmp_path / "other", "cartpole-pome", "Acrobot-v1", 3,
                     {"losses/entropy": [0.5] * 4})
    (runs / "cartpole-pome-clean" / "Acrobot-v1").mkdir(parents=True)
    clean.rename(runs / "cartpole-pome-clean" / "Acrobot-v1" / "seed3")
    make_run(runs, "cartpole-ppo", "Acrobot-v1", 1, {"losses/entropy": [0.5] * 4})
    make_run(runs, "cartpole-pome", "Acrobot-v1", 2, {"losses/entropy": [0.5] * 4})
    every = build_report(runs)
    chosen = build_report(runs, presets=["cartpole-ppo", "cartpole-pome"])
    assert {r.preset for r in chosen.runs} == {"cartpole-ppo", "cartpole-pome"}
    assert {c.preset for c in chosen.cells} == {"cartpole-ppo", "cartpole-pome"}
    assert every.intervals is not None and chosen.intervals is not None
    assert every.intervals.tasks == ("Acrobot-v1",)
    assert set(chosen.intervals.tasks) == {"Acrobot-v1", "CartPole-v1"}
    # --envs: CartPole alone, where the third preset has no run; P(POME > PPO) there is the
    # hand count of the first test, 4 of 6.
    one = build_report(runs, envs=["CartPole-v1"])
    assert {r.env for r in one.runs} == {"CartPole-v1"}
    assert one.intervals is not None and one.intervals.tasks == ("CartPole-v1",)
    assert "cartpole-pome-clean" not in one.intervals.presets
    (got,) = one.intervals.improvements
    assert (got.preset, got.baseline) == ("cartpole-pome", "cartpole-ppo")
    assert got.estimate.point == pytest.approx(4 / 6)


@pytest.mark.parametrize(("presets", "expected"), [
    ("cartpole-ppo,mujoco-ppo", "--presets: no run of mujoco-ppo in the report's directories; "
                                "their presets are cartpole-ppo, cartpole-pome"),
    (",", "--presets: expected a comma-separated list, got ','"),
])
def test_an_unknown_preset_is_one_line_and_nothing_written(runs, tmp_path, presets,
                                                           expected) -> None:
    out = tmp_path / "report"
    code, _, err = pome_in_process("report", str(runs), "--out", str(out), "--presets", presets)
    (line,) = err.strip().splitlines()
    assert code == 2 and line == "error: " + expected, line
    assert not out.exists()


def test_an_env_without_runs_is_one_line_and_nothing_written(runs, tmp_path) -> None:
    out = tmp_path / "report"
    code, _, err = pome_in_process("report", str(runs), "--out", str(out),
                                   "--envs", "CartPole-v1,Hopper-v4")
    (line,) = err.strip().splitlines()
    assert code == 2 and line == ("error: --envs: no run on Hopper-v4 in the report's "
                                  "directories; their envs are CartPole-v1"), line
    assert not out.exists()


@pytest.mark.parametrize(("given", "expected"), [
    ("MinAtar/Breakout-v1", "MinAtar-Breakout"),  # as pome sweep --envs takes it
    ("MinAtar-Breakout", "MinAtar-Breakout"),  # as the run directories name it
    ("BreakoutNoFrameskip-v4", "Breakout"),
    ("Hopper-v4", "Hopper-v4"),
    ("Walker2d-v4", None),
])
def test_an_env_is_found_under_the_reports_name(given, expected) -> None:
    from pome_cli.experiments.report import _report_env

    assert _report_env(given, ["MinAtar-Breakout", "Breakout", "Hopper-v4"]) == expected
