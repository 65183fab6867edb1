"""A resume restores everything a run's next iteration depends on, and survives a killed write.

A trainer paused after ``K`` iterations is reloaded from its ``latest.pt`` in a fresh process;
every tensor and generator state of the reloaded trainer must equal the paused one's, and
iteration ``K + 1`` must then give the same metrics and parameters on both.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import torch

from pome_cli.learning.learner import PPOTrainer
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import load_checkpoint
from pome_cli.runs.metrics import IterationMetrics
from pome_cli.runs.run_dir import create_run_dir
from pome_cli.runs.run_logger import RunLogger
from tests.helpers import ROOT, generous, run_pome

pytestmark = pytest.mark.timeout(generous(180))

K = 3
"""Iterations before the pause."""
ITERATIONS = 10
# A linear α schedule and the annealed model learning rate make α and model_lr differ from
# their initial values at the pause.
OVERRIDES = ["env.num_envs=2", "ppo.num_steps=16", "pome.alpha_schedule=linear"]
OPTIONS = {"ppo.total_timesteps": 32 * ITERATIONS}
VOLATILE = {"charts/SPS", "time/rollout_s", "time/env_s", "time/policy_s",
            "time/advantages_s", "time/model_train_s", "time/update_s", "time/model_fit_wait_s"}
COMPONENTS = ("agent", "optimizer", "dynamics_model", "model_optimizer", "wrapper_generator",
              "action_generator", "minibatch_generator", "alpha", "model_lr", "iteration",
              "global_step")


def live_state(trainer: PPOTrainer) -> dict[str, Any]:
    """What a trainer's next iteration depends on, read from its live objects (cloned).

    Read from the modules, optimizers and generators themselves, not through
    ``PPOTrainer.state_dict``, so that a field missing from the checkpoint shows up here.
    """
    wrapper = trainer.envs.pome
    assert wrapper.dynamics_model is not None and wrapper.model_optimizer is not None
    state = {
        "agent": trainer.agent.state_dict(),
        "optimizer": trainer.optimizer.state_dict(),
        "dynamics_model": wrapper.dynamics_model.state_dict(),
        "model_optimizer": wrapper.model_optimizer.state_dict(),
        "wrapper_generator": wrapper._generator.get_state(),
        "action_generator": trainer.action_generator.get_state(),
        "minibatch_generator": trainer.minibatch_generator.get_state(),
        "alpha": wrapper.alpha,
        "model_lr": wrapper.model_lr,
        "iteration": trainer.iteration,
        "global_step": trainer.global_step,
    }
    return _clone(state)


def _clone(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, dict):
        return {k: _clone(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_clone(v) for v in value)
    return value


def differences(a: Any, b: Any, where: str = "") -> list[str]:
    """Where two nested structures of tensors and plain data differ (exactly)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)):
            return [f"{where}: {type(a).__name__} vs {type(b).__name__}"]
        if a.dtype != b.dtype or a.shape != b.shape or not torch.equal(a, b):
            return [f"{where}: tensors differ"]
        return []
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{where}: keys {sorted(map(str, a))} vs {sorted(map(str, b))}"]
        return [d for k in a for d in differences(a[k], b[k], f"{where}/{k}")]
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [f"{where}: lengths {len(a)} vs {len(b)}"]
        pairs = enumerate(zip(a, b, strict=True))
        return [d for i, (x, y) in pairs for d in differences(x, y, f"{where}[{i}]")]
    same = a == b or (isinstance(a, float) and isinstance(b, float)
                      and math.isnan(a) and math.isnan(b))
    return [] if same else [f"{where}: {a!r} vs {b!r}"]


def stable(metrics: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if k not in VOLATILE}


def new_logger(run_dir: Path, trainer: PPOTrainer, resume_step: int | None = None) -> RunLogger:
    return RunLogger(run_dir, config=config_mod.to_dict(trainer.cfg), run_name=run_dir.name,
                     tensorboard=False, resume_step=resume_step)


def train_logged(trainer: PPOTrainer, run_dir: Path, rows: list[dict[str, Any]] | None = None,
                 max_iterations: int | None = None, resume_step: int | None = None) -> None:
    """Trains as ``pome run`` does (the recent-score display starts from the games already
    logged), appending each iteration's :func:`stable` metrics to ``rows``."""
    logger = new_logger(run_dir, trainer, resume_step)
    try:
        trainer.train(run_dir, logger, max_iterations=max_iterations,
                      on_iteration=None if rows is None else lambda m: rows.append(stable(m)),
                      recent_scores=logger.recent_scores())
    finally:
        logger.close()


# The load side, in a fresh interpreter: a new PPOTrainer from the checkpoint's config, its
# state before and after load_state_dict, then one more iteration in a run dir of its own.
CHILD = """
import sys
from pathlib import Path
import torch
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import load_checkpoint
from pome_cli.learning.learner import PPOTrainer
from tests.learning.test_resume_state import live_state, new_logger

checkpoint, run_dir, out = map(Path, sys.argv[1:4])
run_dir.mkdir(parents=True)
state = load_checkpoint(checkpoint)
trainer = PPOTrainer(config_mod.from_dict(state["config"]))
fresh = live_state(trainer)
trainer.load_state_dict(state)
loaded = live_state(trainer)
rows = []
logger = new_logger(run_dir, trainer)
result = trainer.train(run_dir, logger, max_iterations=1,
                       on_iteration=lambda metrics: rows.append(dict(metrics)))
logger.close()
trainer.close()
torch.save({"fresh": fresh, "loaded": loaded, "rows": rows, "status": result.status,
            "after": live_state(trainer)}, out)
"""


def child_env() -> dict[str, str]:
    """This checkout first on the child's path (an editable install may point elsewhere)."""
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return {**os.environ, "PYTHONPATH": path, "PYTHONUNBUFFERED": "1"}


def make_paused_run(run_dir: Path) -> tuple[PPOTrainer, RunLogger, dict[str, Any]]:
    """A run directory whose trainer paused after K iterations; (trainer, logger, live state)."""
    cfg = config_mod.resolve("cartpole-pome", OVERRIDES, OPTIONS)
    assert cfg.num_iterations == ITERATIONS and cfg.checkpoint_every > ITERATIONS
    create_run_dir(run_dir, cfg)
    trainer = PPOTrainer(cfg)
    logger = new_logger(run_dir, trainer)
    result = trainer.train(run_dir, logger, max_iterations=K)
    assert (result.status, result.iteration, result.global_step) == ("paused", K, 32 * K)
    assert result.checkpoint == run_dir / "checkpoints" / "latest.pt"
    return trainer, logger, live_state(trainer)


def test_a_reloaded_trainer_restores_everything_and_continues_identically(tmp_path: Path):
    trainer, logger, paused = make_paused_run(tmp_path / "run")
    try:
        latest = tmp_path / "run" / "checkpoints" / "latest.pt"
        out = tmp_path / "child.pt"
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(latest), str(tmp_path / "reloaded"), str(out)],
            cwd=ROOT, env=child_env(), capture_output=True, text=True, timeout=generous(120))
        assert proc.returncode == 0, proc.stderr[-4000:]
        child = torch.load(out, weights_only=True)

        # Before loading, the fresh trainer differs in every component: none of the checks
        # below passes by default.
        assert set(paused) == set(COMPONENTS)
        for name in COMPONENTS:
            assert differences(child["fresh"][name], paused[name]), (
                f"{name} of a fresh trainer already equals the paused one's")
        # After loading, it equals the paused trainer in every tensor and generator state.
        for name in COMPONENTS:
            assert not differences(child["loaded"][name], paused[name], name), (
                differences(child["loaded"][name], paused[name], name)[:5])

        # Iteration K + 1: continued in this process, and in the reloaded one.
        rows: list[IterationMetrics] = []
        result = trainer.train(tmp_path / "run", logger, max_iterations=1,
                               on_iteration=rows.append)
        assert result.status == child["status"] == "paused"
        assert len(rows) == len(child["rows"]) == 1
        assert rows[0]["iteration"] == K + 1
        assert not differences(stable(child["rows"][0]), stable(rows[0]), "metrics")
        after = live_state(trainer)
        assert after["iteration"] == K + 1
        assert differences(after["agent"], paused["agent"]), "iteration K+1 changed nothing"
        assert not differences(child["after"], after, "after"), (
            differences(child["after"], after, "after")[:5])
    finally:
        logger.close()
        trainer.close()


# The writer side: a second checkpoint whose write is still in progress (half its bytes in
# the temporary file, the process asleep) when the parent SIGKILLs the process.
KILLED_WRITER = """
import io, sys, time
from pathlib import Path
import torch
from pome_cli.runs.checkpoint import load_checkpoint, save_checkpoint

latest, ready = Path(sys.argv[1]), Path(sys.argv[2])
state = load_checkpoint(latest)
state["iteration"] += 1
state["global_step"] += 32
real_save = torch.save

def stalled_save(obj, f):
    buffer = io.BytesIO()
    real_save(obj, buffer)
    data = buffer.getvalue()
    f.write(data[: len(data) // 2])
    f.flush()
    ready.write_text("stalled")
    time.sleep(120)

torch.save = stalled_save
save_checkpoint(latest, state)
"""


def test_a_sigkill_during_a_checkpoint_write_keeps_the_previous_one(tmp_path: Path):
    run_dir = tmp_path / "run"
    trainer, logger, paused = make_paused_run(run_dir)
    logger.close()
    trainer.close()
    checkpoints = run_dir / "checkpoints"
    latest = checkpoints / "latest.pt"
    before = latest.read_bytes()
    ready = tmp_path / "writing"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(latest), str(ready)],
                            cwd=ROOT, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + generous(90)
        while not ready.exists():
            if proc.poll() is not None:
                pytest.fail(f"the writer exited ({proc.returncode}) before it stalled: "
                            f"{proc.stderr.read()[-4000:]}")
            if time.monotonic() > deadline:
                pytest.fail("the writer never reached the middle of its checkpoint write")
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=generous(30))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == -signal.SIGKILL

    # latest.pt is the first checkpoint, as it was; the killed write left only its hidden
    # temporary file (half a checkpoint) beside it.
    assert latest.read_bytes() == before
    state = load_checkpoint(latest)
    assert (state["iteration"], state["global_step"]) == (K, 32 * K)
    assert not differences(state["agent"], paused["agent"], "agent")
    leftovers = sorted(p for p in checkpoints.iterdir() if p.name != "latest.pt")
    assert [p.name[:11] for p in leftovers] == [".latest.pt."], leftovers
    assert leftovers[0].suffix == ".tmp" and 0 < leftovers[0].stat().st_size < len(before)

    # Resuming ignores the leftover: it continues from iteration K and finishes the run.
    proc = run_pome("run", "--resume", str(run_dir), timeout=180, cwd=ROOT,
                    env={"PYTHONPATH": child_env()["PYTHONPATH"]})
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert f"resuming {run_dir} at iteration {K}, step {32 * K}" in proc.stderr
    final = load_checkpoint(checkpoints / "final.pt")
    assert (final["iteration"], final["global_step"]) == (ITERATIONS, 32 * ITERATIONS)
    with (run_dir / "metrics.csv").open() as f:
        iterations = [line.split(",")[1] for line in f.read().splitlines()[1:]]
    assert iterations == [str(i) for i in range(1, ITERATIONS + 1)]
