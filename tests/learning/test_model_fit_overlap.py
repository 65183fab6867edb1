"""``model_fit``: where the learner fits the dynamics model on its own thread or in its own
process, and what it writes then: the inline run's metrics rows and checkpoints, each row once
its fit is joined, never a checkpoint ahead of ``metrics.csv``."""

from __future__ import annotations

import csv
import math
import multiprocessing
from pathlib import Path
from typing import Any

import pytest
import torch

from pome_cli.learning import learner as learner_mod
from pome_cli.learning.learner import PPOTrainer
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import load_checkpoint
from pome_cli.runs.metrics import IterationMetrics
from pome_cli.runs.run_dir import create_run_dir
from pome_cli.runs.run_logger import RunLogger
from pome_cli.runs.runtime import resolve_model_fit
from tests.helpers import pome_in_process

CPU, CUDA = torch.device("cpu"), torch.device("cuda")


@pytest.mark.parametrize(
    ("mode", "device", "threads", "cores", "conv", "want", "notice"),
    [
        ("inline", CPU, 1, 2, True, "inline", None),
        ("auto", CPU, 1, 2, True, "background", None),
        ("auto", CPU, 1, 2, False, "process", None),
        ("auto", CPU, 2, 2, True, "inline", None),
        ("auto", CPU, 2, 2, False, "inline", None),
        ("auto", CPU, 1, 1, True, "inline", None),
        ("auto", CUDA, 1, 16, True, "inline", None),
        ("background", CPU, 1, 2, True, "background", None),
        ("background", CPU, 2, 2, True, "inline", "beside torch's 2 threads"),
        ("background", CPU, 1, 1, True, "inline", "this process may use 1"),
        ("background", CPU, 1, 2, False, "inline", "does not pay for an MLP"),
        ("background", CUDA, 1, 1, False, "background", None),
        ("background", torch.device("mps"), 1, 8, True, "inline", "not mps"),
        ("process", CPU, 1, 2, False, "process", None),
        ("process", CPU, 1, 2, True, "process", None),
        ("process", CPU, 1, 1, False, "inline", "model_fit=process needs a CPU core"),
        ("process", CUDA, 1, 16, False, "inline", "runs on the CPU, not cuda"),
    ],
)
def test_resolve_model_fit(
    mode: str, device: torch.device, threads: int, cores: int, conv: bool, want: str,
    notice: str | None,
) -> None:
    got, line = resolve_model_fit(mode, device, threads=threads, cores=cores, conv_model=conv)
    assert got == want
    if notice is None:
        assert line is None
    else:
        assert line is not None and notice in line and "\n" not in line
        assert line.endswith("the dynamics model trains inline")


def test_background_on_one_core_is_a_notice_and_an_inline_run(monkeypatch: Any) -> None:
    monkeypatch.setattr(learner_mod, "cpu_cores", lambda: 1)
    code, out, err = pome_in_process(
        "run", "--preset", "minatar-pome", "--dry-run", "model_fit=background",
        "env.num_envs=2", "ppo.num_steps=8",
    )
    assert code == 0, err
    assert "model_fit=background needs a CPU core beside torch's 1 thread" in err
    assert "model fit in background" not in out


def test_auto_is_background_for_the_grid_model_on_a_free_core(monkeypatch: Any) -> None:
    monkeypatch.setattr(learner_mod, "cpu_cores", lambda: 2)
    code, out, err = pome_in_process(
        "run", "--preset", "minatar-pome", "--dry-run", "env.num_envs=2", "ppo.num_steps=8",
    )
    assert code == 0, err
    assert "model fit in background" in out and "model_fit" not in err


def _train(run_dir: Path, model_fit: str, stop: Any = None, on_iteration: Any = None,
           preset: str = "minatar-pome") -> PPOTrainer:
    cfg = config_mod.resolve(
        preset,
        ["env.num_envs=2", "ppo.num_steps=16", "checkpoint_every=3", f"model_fit={model_fit}"],
        {"ppo.total_timesteps": 7 * 32},
    )
    create_run_dir(run_dir, cfg)
    trainer = PPOTrainer(cfg)
    assert trainer.model_fit == model_fit
    logger = RunLogger(run_dir, config=config_mod.to_dict(cfg), run_name=run_dir.name,
                       tensorboard=False)
    try:
        trainer.train(run_dir, logger, stop=stop, on_iteration=on_iteration)
    finally:
        logger.close()
        trainer.close()
    return trainer


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open(newline="") as f:
        return [{k: v for k, v in row.items() if not k.startswith("time/") and k != "charts/SPS"}
                for row in csv.DictReader(f)]


@pytest.fixture
def two_cores(monkeypatch: Any, one_thread: None) -> None:
    """Two usable cores and one torch thread: a free core for the fit."""
    monkeypatch.setattr(learner_mod, "cpu_cores", lambda: 2)


def test_auto_is_a_process_for_the_mlp_model_on_a_free_core(monkeypatch: Any) -> None:
    monkeypatch.setattr(learner_mod, "cpu_cores", lambda: 2)
    code, out, err = pome_in_process(
        "run", "--preset", "cartpole-pome", "--dry-run", "env.num_envs=2", "ppo.num_steps=8",
    )
    assert code == 0, err
    assert "model fit in its own process" in out and "model_fit" not in err


@pytest.mark.usefixtures("two_cores")
@pytest.mark.parametrize(("preset", "model_fit"),
                         [("minatar-pome", "background"), ("cartpole-pome", "process")])
def test_a_deferred_run_writes_the_inline_runs_rows_and_checkpoints(
    tmp_path: Path, preset: str, model_fit: str
) -> None:
    seen: list[int] = []
    _train(tmp_path / "inline", "inline", preset=preset)
    _train(tmp_path / "background", model_fit, preset=preset,
           on_iteration=lambda m: seen.append(int(m["iteration"])))
    want, got = _rows(tmp_path / "inline"), _rows(tmp_path / "background")
    assert len(got) == 7 and got == want
    assert seen == list(range(1, 8))  # each row once, in order
    assert all(math.isfinite(float(row["pome/model_train_loss"])) for row in got)
    with (tmp_path / "background" / "metrics.csv").open(newline="") as f:
        times = [float(row["time/model_train_s"]) for row in csv.DictReader(f)]
    assert all(t > 0 for t in times)
    for name in ("latest.pt", "final.pt"):
        a = load_checkpoint(tmp_path / "inline" / "checkpoints" / name)
        b = load_checkpoint(tmp_path / "background" / "checkpoints" / name)
        assert a["iteration"] == b["iteration"] == 7
        for key, tensor in a["wrapper"]["dynamics_model"].items():
            assert torch.equal(tensor, b["wrapper"]["dynamics_model"][key]), key


class _StopAt:
    """Set once the learner has reported iteration ``at``."""

    def __init__(self, at: int) -> None:
        self.at, self.set = at, False

    def __bool__(self) -> bool:
        return self.set

    def __call__(self, metrics: IterationMetrics) -> None:
        self.set = self.set or int(metrics["iteration"]) >= self.at


@pytest.mark.usefixtures("two_cores")
@pytest.mark.parametrize(("preset", "model_fit"),
                         [("minatar-pome", "background"), ("cartpole-pome", "process")])
def test_a_stop_writes_every_row_before_its_checkpoint(
    tmp_path: Path, preset: str, model_fit: str
) -> None:
    _train(tmp_path / "inline", "inline", preset=preset)
    stop = _StopAt(4)  # reported once rollout 5 has ended: the run stops after iteration 5
    _train(tmp_path / "background", model_fit, preset=preset, stop=stop, on_iteration=stop)
    rows = _rows(tmp_path / "background")
    latest = load_checkpoint(tmp_path / "background" / "checkpoints" / "latest.pt")
    assert latest["iteration"] == len(rows) == 5
    assert rows == _rows(tmp_path / "inline")[:5]
    assert multiprocessing.active_children() == []  # a fit's worker ends with its run
