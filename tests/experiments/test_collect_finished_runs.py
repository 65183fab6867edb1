"""``docs/results/collect_finished_runs.py``: finished runs' CSVs, config and provenance into a
committed result folder, never checkpoints; an identical run already there is left alone,
another one refused in one line."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from tests.helpers import ROOT

SCRIPT = ROOT / "docs" / "results" / "collect_finished_runs.py"


def _module():
    spec = importlib.util.spec_from_file_location("collect_finished_runs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(sweep: Path, key: str, scores: list[float], finished: bool = True,
         provenance: str | None = None) -> Path:
    run = sweep / key
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.yaml").write_text("seed: 1\n")
    if provenance is not None:
        (run / "provenance.json").write_text(provenance)
    (run / "metrics.csv").write_text("global_step\n128\n")
    rows = "".join(f"{128 * (i + 1)},{s}\n" for i, s in enumerate(scores))
    (run / "episodes.csv").write_text("global_step,score\n" + rows)
    (run / "checkpoints" / "latest.pt").write_bytes(b"x")
    if finished:
        (run / "checkpoints" / "final.pt").write_bytes(b"x")
    return run


def test_finished_runs_are_copied_without_checkpoints(tmp_path: Path, capsys) -> None:
    collect = _module()
    sweep, into = tmp_path / "sweep", tmp_path / "runs"
    _run(sweep, "minatar-ppo/MinAtar-Breakout/seed1", [1.0, 3.0], provenance='{"format": 1}')
    _run(sweep, "minatar-ppo/MinAtar-Breakout/seed2", [2.0], finished=False)
    _run(sweep, "minatar-ppo/MinAtar-Breakout/seed3", [4.0])  # an older run: no provenance
    assert collect.main([str(sweep), "--into", str(into)]) == 0
    out = capsys.readouterr().out
    assert out == ("minatar-ppo/MinAtar-Breakout/seed1: 2 games, last-100 mean 2.00\n"
                   "minatar-ppo/MinAtar-Breakout/seed3: 1 games, last-100 mean 4.00\n")
    copied = into / "minatar-ppo/MinAtar-Breakout/seed1"
    assert sorted(p.name for p in copied.iterdir()) == ["config.yaml", "episodes.csv",
                                                        "metrics.csv", "provenance.json"]
    assert (copied / "provenance.json").read_text() == '{"format": 1}'
    older = into / "minatar-ppo/MinAtar-Breakout/seed3"
    assert sorted(p.name for p in older.iterdir()) == ["config.yaml", "episodes.csv",
                                                       "metrics.csv"]
    assert not (into / "minatar-ppo/MinAtar-Breakout/seed2").exists()  # not finished
    assert not list(copied.parent.glob(".*"))  # no staging directory left behind
    # Again: the identical run is left alone.
    assert collect.main([str(sweep), "--into", str(into)]) == 0
    assert capsys.readouterr().out == ""


def test_another_run_of_the_same_key_is_refused(tmp_path: Path, capsys) -> None:
    collect = _module()
    into = tmp_path / "runs"
    _run(tmp_path / "a", "p/env/seed1", [1.0])
    _run(tmp_path / "b", "p/env/seed1", [5.0])
    assert collect.main([str(tmp_path / "a"), "--into", str(into)]) == 0
    capsys.readouterr()
    assert collect.main([str(tmp_path / "b"), "--into", str(into)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already holds another run of p/env/seed1" in err
    assert "episodes.csv" in err
    assert (into / "p/env/seed1/episodes.csv").read_text().endswith("128,1.0\n")


def test_keep_committed_keeps_the_committed_copy_of_a_rerun(tmp_path: Path, capsys) -> None:
    collect = _module()
    into = tmp_path / "runs"
    _run(tmp_path / "a", "p/env/seed1", [1.0])
    _run(tmp_path / "b", "p/env/seed1", [5.0])  # the same config, rerun: other scores
    assert collect.main([str(tmp_path / "a"), "--into", str(into)]) == 0
    capsys.readouterr()
    assert collect.main([str(tmp_path / "b"), "--into", str(into), "--keep-committed"]) == 0
    assert capsys.readouterr().out == ("p/env/seed1: kept the committed copy (episodes.csv of "
                                       "this rerun differ)\n")
    assert (into / "p/env/seed1/episodes.csv").read_text().endswith("128,1.0\n")
    # Another config under the same key is still refused.
    other = _run(tmp_path / "c", "p/env/seed1", [1.0])
    (other / "config.yaml").write_text("seed: 1\nlr: 0.1\n")
    assert collect.main([str(tmp_path / "c"), "--into", str(into), "--keep-committed"]) == 2
    assert "config.yaml" in capsys.readouterr().err


@pytest.mark.parametrize("missing", ["nothing-here"])
def test_a_missing_sweep_directory_is_one_line(tmp_path: Path, capsys, missing: str) -> None:
    collect = _module()
    assert collect.main([str(tmp_path / missing), "--into", str(tmp_path / "runs")]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path / missing} is not a directory\n"


def test_provenance_is_compared_where_both_copies_have_it(tmp_path: Path, capsys) -> None:
    collect = _module()
    into = tmp_path / "runs"
    _run(tmp_path / "old", "p/env/seed1", [1.0])  # committed before runs recorded provenance
    assert collect.main([str(tmp_path / "old"), "--into", str(into)]) == 0
    _run(tmp_path / "a", "p/env/seed1", [1.0], provenance='{"commit": "a"}')
    capsys.readouterr()
    assert collect.main([str(tmp_path / "a"), "--into", str(into)]) == 0  # the same run
    assert capsys.readouterr().out == ""
    assert not (into / "p/env/seed1/provenance.json").exists()  # the committed copy as it was
    committed = into / "p/env/seed1"
    (committed / "provenance.json").write_text('{"commit": "b"}')  # from another commit
    assert collect.main([str(tmp_path / "a"), "--into", str(into)]) == 2
    err = capsys.readouterr().err
    assert "already holds another run of p/env/seed1 (provenance.json differ)" in err
    assert collect.main([str(tmp_path / "a"), "--into", str(into), "--keep-committed"]) == 0
    assert capsys.readouterr().out == ("p/env/seed1: kept the committed copy (provenance.json "
                                       "of this rerun differ)\n")
    assert (committed / "provenance.json").read_text() == '{"commit": "b"}'
