"""``pome sweep``: runs on a local Ray, skips what is finished, resumes, reports failures."""

from __future__ import annotations

import fcntl
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from pome_cli.experiments.sweep.jobs import thread_overrides
from pome_cli.experiments.sweep.lock import LOCK_FILE, is_locked
from pome_cli.experiments.sweep.outcome import classify_exit
from pome_cli.experiments.sweep.plan import Plan, split_list
from pome_cli.experiments.sweep.ray_backend import parse_address
from pome_cli.runs.checkpoint import load_checkpoint
from pome_cli.runs.errors import UserError
from pome_cli.runs.formatting import duration
from pome_cli.runs.run_state import read_last_row
from tests.helpers import generous, pome_in_process, run_pome

# Tests that start Ray (in this process or in a subprocess) fail alone if Ray hangs.
pytestmark = pytest.mark.timeout(generous(300))

BUDGET = ["--total-timesteps", "1024", "--cpus-per-run", "1", "env.num_envs=2",
          "ppo.num_steps=64"]
TINY = ["--presets", "cartpole-ppo,cartpole-pome", "--envs", "CartPole-v1", "--seeds", "1,2",
        *BUDGET]
KEYS = [f"{p}/CartPole-v1/seed{s}" for p in ("cartpole-ppo", "cartpole-pome") for s in (1, 2)]


def state(sweep_dir: Path) -> dict:
    return json.loads((sweep_dir / "sweep.json").read_text())


def start_sweep(args: list[str]) -> subprocess.Popen[str]:
    """``pome sweep ARGS`` as a subprocess (its own Ray), output captured."""
    return subprocess.Popen([sys.executable, "-m", "pome_cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def end(proc: subprocess.Popen[str]) -> None:
    """Stops a sweep subprocess a failing test leaves behind (SIGTERM, then SIGKILL)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.communicate(timeout=generous(60))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def wait_until(ready: Callable[[], bool], proc: subprocess.Popen[str], what: str,
               timeout: float = 180) -> None:
    """Returns once ``ready()``; fails the test (never goes on) if the sweep exits first or
    ``timeout`` passes, so no signal is ever sent to a sweep that is not where it should be."""
    deadline = time.monotonic() + timeout
    while not ready():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the sweep exited ({proc.returncode}) before {what}:\n"
                        f"{out[-2000:]}{err[-3000:]}")
        if time.monotonic() > deadline:
            end(proc)
            pytest.fail(f"no sign within {timeout:.0f}s that {what}; the sweep was stopped "
                        "rather than signalled")
        time.sleep(0.1)


def logged_rows(path: Path) -> int:
    """Complete data rows of a metrics.csv (0 when it does not exist yet)."""
    try:
        return max(0, path.read_text().count("\n") - 1)
    except FileNotFoundError:
        return 0


def mtimes(sweep_dir: Path) -> dict[str, int]:
    """Modification times of every file under the run directories and logs."""
    return {str(p.relative_to(sweep_dir)): p.stat().st_mtime_ns
            for p in sweep_dir.rglob("*")
            if p.is_file() and p.name not in ("sweep.json", ".sweep.lock")}


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module; ``pome sweep`` in this process uses it."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def finished_sweep(local_ray, tmp_path_factory) -> tuple[Path, int, str, str]:
    sweep_dir = tmp_path_factory.mktemp("sweep") / "out"
    code, out, err = pome_in_process("sweep", *TINY, "--out", str(sweep_dir))
    return sweep_dir, code, out, err


# ----------------------------------------------------------------------- a full sweep
def test_sweep_finishes_every_run(finished_sweep):
    sweep_dir, code, out, err = finished_sweep
    assert code == 0, out + err
    assert "4 finished, 0 failed, 0 left" in out
    for key in KEYS:
        run = sweep_dir / key
        for name in ("config.yaml", "metrics.csv", "episodes.csv", "checkpoints/final.pt"):
            assert (run / name).is_file(), (key, name)
        assert read_last_row(run / "metrics.csv")["global_step"] == "1024"
        assert "done   " + key in err
    data = state(sweep_dir)
    assert data["plan"] == {
        "presets": ["cartpole-ppo", "cartpole-pome"], "envs": ["CartPole-v1"],
        "seeds": [1, 2], "total_timesteps": 1024,
        "overrides": ["env.num_envs=2", "ppo.num_steps=64"],
    }
    assert sorted(data["runs"]) == sorted(KEYS)
    for entry in data["runs"].values():
        assert (entry["state"], entry["action"], entry["attempts"]) == ("finished", "new", 1)
        assert [(a["attempt"], a["state"], a["returncode"]) for a in entry["history"]] == [
            (1, "finished", 0)]
        assert entry["steps"] == entry["total_steps"] == 1024
        assert entry["sps"] > 0
    from pome_cli.runs.run_dir import load_run_config

    cfg = load_run_config(sweep_dir / "cartpole-pome/CartPole-v1/seed2")
    assert (cfg.seed, cfg.pome.target, cfg.torch_threads, cfg.env.num_envs) == (2, "pome", 1, 2)
    assert load_run_config(sweep_dir / KEYS[0]).pome.target == "model_free"


def test_rerun_starts_nothing_and_a_deleted_final_resumes_only_that_run(finished_sweep):
    sweep_dir, code, _, _ = finished_sweep
    assert code == 0
    before = mtimes(sweep_dir)
    code, out, err = pome_in_process("sweep", *TINY, "--out", str(sweep_dir))
    assert code == 0, out + err
    assert "all 4 runs are finished; nothing to start" in out
    assert mtimes(sweep_dir) == before
    assert all(r["attempts"] == 1 for r in state(sweep_dir)["runs"].values())

    target = "cartpole-pome/CartPole-v1/seed1"
    (sweep_dir / target / "checkpoints" / "final.pt").unlink()
    code, out, err = pome_in_process("sweep", *TINY, "--out", str(sweep_dir))
    assert code == 0, out + err
    assert "3 finished, 1 to resume, 0 to start" in out
    assert (sweep_dir / target / "checkpoints" / "final.pt").is_file()
    log = (sweep_dir / "logs" / f"{target}.log").read_text()
    assert log.count("==== ") == 2 and f"--resume {sweep_dir / target}" in log
    after = mtimes(sweep_dir)
    changed = {k for k in before if after.get(k) != before[k]}
    assert changed and all(k.startswith((target, f"logs/{target}")) for k in changed), changed
    runs = state(sweep_dir)["runs"]
    assert (runs[target]["action"], runs[target]["attempts"]) == ("resume", 2)
    assert [a["action"] for a in runs[target]["history"]] == ["new", "resume"]
    assert all(runs[k]["attempts"] == 1 for k in KEYS if k != target)
    assert all(r["state"] == "finished" for r in runs.values())


def test_a_failing_run_is_reported_and_the_others_finish(local_ray, tmp_path):
    # The dynamics model's Adam refuses a negative learning rate: only the POME preset has
    # a dynamics model, so only its run fails, and only when it starts.
    args = ["sweep", "--presets", "cartpole-ppo,cartpole-pome", "--envs", "CartPole-v1",
            "--seeds", "1", *BUDGET, "pome.model_lr=-1.0", "--out", str(tmp_path)]
    code, out, err = pome_in_process(*args)
    assert code == 1, out + err
    runs = state(tmp_path)["runs"]
    ppo, pome = runs["cartpole-ppo/CartPole-v1/seed1"], runs["cartpole-pome/CartPole-v1/seed1"]
    assert ppo["state"] == "finished"
    assert (tmp_path / "cartpole-ppo/CartPole-v1/seed1/checkpoints/final.pt").is_file()
    assert pome["state"] == "failed"
    assert "Invalid learning rate: -1.0" in pome["error"]
    assert "FAILED cartpole-pome/CartPole-v1/seed1" in err
    # A user error (exit 2) would fail the same way again: not retried, even with retries left.
    assert pome["attempts"] == 1 and "retry  " not in err
    assert [(a["attempt"], a["returncode"]) for a in pome["history"]] == [(1, 2)]
    (line,) = [ln for ln in out.splitlines() if "failed: cartpole-pome/CartPole-v1/seed1: " in ln]
    assert "Invalid learning rate: -1.0" in line, out
    # Rerunning retries the failed run only.
    code, out, err = pome_in_process(*args)
    assert code == 1, out + err
    runs = state(tmp_path)["runs"]
    assert runs["cartpole-pome/CartPole-v1/seed1"]["attempts"] == 2
    assert runs["cartpole-ppo/CartPole-v1/seed1"]["attempts"] == 1


@pytest.mark.slow
@pytest.mark.timeout(generous(600))
def test_interrupting_the_sweep_stops_the_runs_and_a_rerun_resumes_them(tmp_path):
    pytest.importorskip("ray")
    args = ["sweep", "--presets", "cartpole-ppo", "--envs", "CartPole-v1", "--seeds", "1,2",
            "--out", str(tmp_path), "--total-timesteps", "40960", "env.num_envs=2",
            "ppo.num_steps=64", "checkpoint_every=5"]
    proc = start_sweep(args)
    metrics = [tmp_path / f"cartpole-ppo/CartPole-v1/seed{s}/metrics.csv" for s in (1, 2)]
    wait_until(lambda: all(logged_rows(m) > 6 for m in metrics), proc,
               "both runs logged 7 iterations")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=generous(120))
    assert proc.returncode == 130, out + err
    assert "rerun the same command to continue" in err
    runs = state(tmp_path)["runs"]
    for key, entry in runs.items():
        assert entry["state"] == "interrupted", (key, entry)
        assert 0 < entry["steps"] < 40960
        assert (tmp_path / key / "checkpoints" / "latest.pt").is_file()
        assert not (tmp_path / key / "checkpoints" / "final.pt").exists()
    again = run_pome(*args, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "0 finished, 2 to resume, 0 to start" in again.stdout
    for key, entry in state(tmp_path)["runs"].items():
        assert (entry["state"], entry["action"], entry["attempts"]) == ("finished", "resume", 2)
        assert read_last_row(tmp_path / key / "metrics.csv")["global_step"] == "40960"


def test_sigterm_of_the_driver_exits_143_with_every_runs_latest_written(tmp_path):
    pytest.importorskip("ray")
    # Runs far longer than the test (8000 iterations), without a periodic checkpoint
    # (checkpoint_every > the iterations): a latest.pt can only come from the SIGTERM.
    args = ["sweep", "--presets", "cartpole-ppo", "--envs", "CartPole-v1", "--seeds", "1,2",
            "--out", str(tmp_path), "--total-timesteps", "1024000", "--cpus-per-run", "1",
            "env.num_envs=2", "ppo.num_steps=64", "checkpoint_every=100000"]
    keys = [f"cartpole-ppo/CartPole-v1/seed{s}" for s in (1, 2)]
    proc = start_sweep(args)
    try:
        wait_until(lambda: all(logged_rows(tmp_path / k / "metrics.csv") > 0 for k in keys),
                   proc, "both runs logged an iteration")
        assert is_locked(tmp_path)
        assert not any((tmp_path / k / "checkpoints" / "latest.pt").exists() for k in keys)
        # While it runs, a second sweep on the directory is refused, in one line.
        code, out, err = pome_in_process(*args)
        assert code == 2, out + err
        assert err.strip() == f"error: another 'pome sweep' is running on {tmp_path}", err
        assert proc.poll() is None, "the refused sweep disturbed the running one"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=generous(150))
    finally:
        end(proc)
    assert proc.returncode == 143, out + err
    assert "rerun the same command to continue" in err
    assert not is_locked(tmp_path)
    runs = state(tmp_path)["runs"]
    assert sorted(runs) == keys
    for key in keys:
        run = tmp_path / key
        checkpoint = load_checkpoint(run / "checkpoints" / "latest.pt")
        assert not (run / "checkpoints" / "final.pt").exists()
        # The checkpoint is that of the last logged iteration: nothing trained was lost.
        last = read_last_row(run / "metrics.csv")
        assert last is not None
        assert checkpoint["global_step"] == int(last["global_step"]) > 0
        assert checkpoint["iteration"] == int(last["iteration"]) < 8000
        assert runs[key]["state"] == "interrupted", runs[key]
        assert runs[key]["history"][-1]["state"] == "interrupted"
        assert runs[key]["steps"] == checkpoint["global_step"]


def test_a_locked_directory_is_refused_in_one_line(tmp_path):
    pytest.importorskip("ray")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    # Hold the lock as a running driver does (pome_cli.experiments.sweep.lock.sweep_lock).
    with (out_dir / LOCK_FILE).open("a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        lock.write("12345@elsewhere\n")
        lock.flush()
        assert is_locked(out_dir)
        for extra in ([], ["--max-concurrent", "1"]):
            code, out, err = pome_in_process("sweep", *TINY, "--out", str(out_dir), *extra)
            assert code == 2, out + err
            assert err.strip() == f"error: another 'pome sweep' is running on {out_dir}", err
            assert out == ""
        assert sorted(p.name for p in out_dir.iterdir()) == [LOCK_FILE]
        assert (out_dir / LOCK_FILE).read_text() == "12345@elsewhere\n"
        fcntl.flock(lock, fcntl.LOCK_UN)
    assert not is_locked(out_dir)


# -------------------------------------------------------------------------- dry run
def test_dry_run_prints_the_plan_and_starts_nothing(tmp_path):
    out_dir = tmp_path / "new"
    code, out, err = pome_in_process("sweep", *TINY, "--out", str(out_dir), "--dry-run",
                                     "--sps", "512", "--max-concurrent", "2")
    assert code == 0, err
    assert "4 runs = 2 presets × 1 env × 2 seeds, 4,096 agent steps" in out
    assert "0 finished, 0 to resume, 4 to start" in out
    assert "512 SPS per run (given by --sps) × 2 concurrent runs" in out
    assert "= 1,024 SPS: about 4s" in out
    assert not out_dir.exists()


def test_dry_run_of_a_finished_sweep_uses_the_measured_sps(finished_sweep):
    sweep_dir = finished_sweep[0]
    before = mtimes(sweep_dir)
    code, out, err = pome_in_process("sweep", *TINY, "--out", str(sweep_dir), "--dry-run")
    assert code == 0, err
    assert "4 finished, 0 to resume, 0 to start; 0 steps left" in out
    assert "median measured over 4 runs of this sweep" in out
    assert mtimes(sweep_dir) == before


def test_paper49_expands_to_the_papers_games(tmp_path):
    code, out, err = pome_in_process(
        "sweep", "--presets", "atari-ppo,atari-decay,atari-nondecay,atari-model-based",
        "--envs", "paper49", "--seeds", "1,2,3", "--out", str(tmp_path / "p"), "--dry-run",
        "--sps", "1000", "--max-concurrent", "100")
    assert code == 0, err
    assert "588 runs = 4 presets × 49 envs × 3 seeds, 5,879,623,680 agent steps" in out
    assert "atari-model-based" in out and "9,999,360" in out


# ------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(("args", "message"), [
    (["--presets", "cartpole-ppo,cartpole-pomme"], "unknown preset 'cartpole-pomme'"),
    (["--envs", "CartPole-v1,NoSuchEnv-v0"], "unknown environment 'NoSuchEnv-v0'"),
    (["ppo.num_stepz=3"], "unknown config key 'ppo.num_stepz'"),
    (["ppo.num_minibatches=3"], "preset cartpole-ppo on CartPole-v1: invalid config"),
    (["env.id=Pong"], "the sweep sets env.id itself; use --envs"),
    (["--seeds", "1,x"], "--seeds: 'x' is not an integer"),
    (["--cpus-per-run", "0"], "--cpus-per-run must be > 0"),
    (["--max-retries", "-1"], "--max-retries must be >= 0, got -1"),
    (["--address", "nohostport:"], "--address 'nohostport:'"),
])
def test_bad_input_exits_2_before_anything_starts(tmp_path, args, message):
    base = {"--presets": "cartpole-ppo,cartpole-pome", "--envs": "CartPole-v1", "--seeds": "1"}
    options = [item for k, v in base.items() if k not in args for item in (k, v)]
    out_dir = tmp_path / "out"
    code, out, err = pome_in_process("sweep", *options, *BUDGET, *args, "--out", str(out_dir))
    assert code == 2, out + err
    assert message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out_dir.exists()


def test_a_directory_of_another_plan_is_refused(finished_sweep):
    sweep_dir = finished_sweep[0]
    before = mtimes(sweep_dir)
    other = [a if a != "1,2" else "1,2,3" for a in TINY]
    for extra in ([], ["--dry-run"]):
        code, out, err = pome_in_process("sweep", *other, "--out", str(sweep_dir), *extra)
        assert code == 2, out + err
        assert f"{sweep_dir} belongs to a different sweep plan" in err
        assert "seeds 1,2;" in err
    assert mtimes(sweep_dir) == before


def test_without_ray_sweep_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    code, _, err = pome_in_process("sweep", *TINY, "--out", str(tmp_path / "x"))
    assert code == 2
    assert 'pip install -e ".[sweep]"' in err
    assert not (tmp_path / "x").exists()


def test_an_unreachable_address_exits_2_quickly(tmp_path):
    pytest.importorskip("ray")
    started = time.monotonic()
    proc = run_pome("sweep", *TINY, "--out", str(tmp_path / "x"), "--address", "127.0.0.1:1",
                    timeout=generous(60))
    assert proc.returncode == 2, proc.stderr
    assert "cannot reach the Ray cluster at 127.0.0.1:1" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert time.monotonic() - started < 30


# ---------------------------------------------------------------------------- helpers
def test_plans_compare_regardless_of_list_order():
    a = Plan(("p", "q"), ("E",), (1, 2), 100, ("x=1",))
    assert a.identity() == Plan(("q", "p"), ("E",), (2, 1), 100, ("x=1",)).identity()
    assert a.identity() != Plan(("p", "q"), ("E",), (1, 2), 200, ("x=1",)).identity()
    assert Plan.from_dict(a.to_dict()) == a
    assert split_list("a, b,a", "--x") == ["a", "b"]
    with pytest.raises(UserError, match="comma-separated"):
        split_list("a,,b", "--x")


def test_exit_codes_map_to_states():
    assert classify_exit(0, True, "") == ("finished", None)
    assert classify_exit(0, False, "")[0] == "failed"
    assert classify_exit(130, False, "") == ("interrupted", "stopped by SIGINT")
    assert classify_exit(143, False, "") == ("interrupted", "stopped by SIGTERM")
    assert classify_exit(-9, False, "") == ("failed", "killed by SIGKILL")
    assert classify_exit(-15, False, "") == ("interrupted", "stopped by SIGTERM")
    assert classify_exit(2, False, "x\nerror: bad thing\n\n") == ("failed", "error: bad thing")


def test_read_last_row_skips_a_row_being_written(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("global_step,x\n1,a\n2,b\n3,")
    assert read_last_row(path) == {"global_step": "2", "x": "b"}
    path.write_text("global_step,x\n")
    assert read_last_row(path) is None
    assert read_last_row(tmp_path / "missing.csv") is None


def test_addresses_and_durations():
    assert parse_address("auto") is None
    assert parse_address("10.0.0.5:6379") == ("10.0.0.5", 6379)
    assert parse_address("ray://head") == ("head", 10001)
    assert parse_address("head") == ("head", 6379)
    assert [duration(s) for s in (5, 125, 7300, 200000)] == ["5s", "2m 05s", "2h 01m",
                                                              "2d 07h"]
    assert duration(float("nan")) == "—"


def test_a_runs_cpus_are_its_torch_threads_and_its_model_fits_inline() -> None:
    assert thread_overrides(1, []) == ["torch_threads=1", "env.num_threads=1", "model_fit=inline"]
    assert thread_overrides(2, ["model_fit=background", "torch_threads=1"]) == [
        "env.num_threads=2"]
