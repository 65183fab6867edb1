"""`pome run` against a run directory it cannot use as asked: one line, exit 2, and the
directory as it was.

A resume checks everything (config.yaml, the device, that it can write, the checkpoint) before
it writes anything; a run directory that is gone wrong (its checkpoints gone, read-only, on a
full disk, on a kernel file system, a file) is named for what it is.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from pome_cli.runs.checkpoint import load_checkpoint
from tests.helpers import pome_in_process, run_pome

SMALL = ["--preset", "cartpole-ppo", "--total-timesteps", "256", "env.num_envs=2",
         "ppo.num_steps=16", "checkpoint_every=4"]
"""8 iterations of 2 envs x 16 steps, a checkpoint every 4: a run of a second or two."""

NO_SUCH_DEVICE = "cuda" if not torch.cuda.is_available() else f"cuda:{torch.cuda.device_count()}"
"""A device this machine does not have: CUDA on a machine without it (the user's case)."""


def pome(*args: str) -> subprocess.CompletedProcess[str]:
    """``pome ARGS`` in this process."""
    code, out, err = pome_in_process(*args)
    return subprocess.CompletedProcess(args, code, out, err)


def assert_one_line_error(proc: subprocess.CompletedProcess[str], *fragments: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ")
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def assert_ends_in_one_line_error(proc: subprocess.CompletedProcess[str], *fragments: str) -> None:
    """A run that started (its summary and progress lines) and then failed: one error line,
    the last, and no traceback (not even a thread's)."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Exception in thread" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert [line for line in lines if line.startswith("error: ")] == lines[-1:], proc.stderr
    for fragment in fragments:
        assert fragment in lines[-1], lines[-1]


def snapshot(directory: Path) -> dict[str, bytes | None]:
    """Every entry under ``directory``: a file's bytes, ``None`` for a folder."""
    return {
        str(p.relative_to(directory)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(directory.rglob("*"))
    }


@pytest.fixture(scope="module")
def paused_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CartPole run stopped at its latest.pt, as an interrupt leaves it (no final.pt)."""
    run_dir = tmp_path_factory.mktemp("template") / "paused"
    proc = pome("run", *SMALL, "--run-dir", str(run_dir))
    assert proc.returncode == 0, proc.stderr
    (run_dir / "checkpoints" / "final.pt").unlink()
    return run_dir


@pytest.fixture
def paused(paused_template: Path, tmp_path: Path) -> Path:
    """A copy of :func:`paused_template` of the test's own."""
    run_dir = tmp_path / "paused"
    shutil.copytree(paused_template, run_dir)
    return run_dir


# ------------------------------------------------------------ --device and --track on resume
@pytest.mark.parametrize("track", [False, True])
def test_a_device_that_is_not_there_changes_nothing_and_a_plain_resume_works(
    paused: Path, track: bool
) -> None:
    before = snapshot(paused)
    extra = ["--track"] if track else []
    proc = run_pome("run", "--resume", str(paused), "--device", NO_SUCH_DEVICE, *extra)
    assert_one_line_error(proc, f"device '{NO_SUCH_DEVICE}' was asked for")
    assert snapshot(paused) == before  # config.yaml byte for byte, and everything else

    proc = pome("run", "--resume", str(paused))
    assert proc.returncode == 0, proc.stderr
    assert "differs" not in proc.stderr
    assert load_checkpoint(paused / "checkpoints" / "final.pt")["global_step"] == 256


def test_a_resume_stopped_before_its_next_checkpoint_leaves_a_run_that_resumes(
    paused: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--device cpu`` rewrites config.yaml, then the run is stopped at once (a second
    Ctrl-C) before its next checkpoint: the checkpoint still says ``device: auto``."""
    from pome_cli.learning.learner import PPOTrainer

    real_train = PPOTrainer.train

    def stopped_at_once(self: PPOTrainer, *args: object, **kwargs: object) -> object:
        raise KeyboardInterrupt

    monkeypatch.setattr(PPOTrainer, "train", stopped_at_once)
    proc = pome("run", "--resume", str(paused), "--device", "cpu")
    assert proc.returncode == 130, proc.stderr
    assert "device: cpu" in (paused / "config.yaml").read_text()
    assert load_checkpoint(paused / "checkpoints" / "latest.pt")["config"]["device"] == "auto"

    monkeypatch.setattr(PPOTrainer, "train", real_train)
    proc = pome("run", "--resume", str(paused))
    assert proc.returncode == 0, proc.stderr
    assert "config.yaml says device: cpu (the checkpoint's: auto)" in proc.stderr
    assert load_checkpoint(paused / "checkpoints" / "final.pt")["config"]["device"] == "cpu"


def test_a_config_file_that_differs_elsewhere_is_still_refused(paused: Path) -> None:
    config = paused / "config.yaml"
    config.write_text(config.read_text().replace("device: auto", "device: cpu")
                      .replace("num_envs: 2", "num_envs: 4"))
    assert_one_line_error(pome("run", "--resume", str(paused)),
                          "differs from its checkpoint's config in env.num_envs",
                          "--restore-config")


# ------------------------------------------------------------------ a run directory gone wrong
def test_a_run_directory_whose_checkpoints_are_gone_is_refused(paused: Path) -> None:
    shutil.rmtree(paused / "checkpoints")
    before = snapshot(paused)
    line = assert_one_line_error(
        pome("run", "--resume", str(paused)),
        f"{paused / 'checkpoints'} is missing", "no checkpoint to continue from",
        f"to start the run over on purpose, in a new directory: pome run --config "
        f"{paused / 'config.yaml'} --run-dir NEW_DIR",
    )
    assert "Traceback" not in line
    assert snapshot(paused) == before  # metrics.csv and the TensorBoard file as they were


def _make_read_only(directory: Path) -> bool:
    """Makes the tree under ``directory`` refuse writes: ``chattr +i`` as root (whom modes do
    not stop), modes otherwise; whether a write is refused now."""
    if os.geteuid() == 0:
        if shutil.which("chattr") is None:
            return False
        subprocess.run(["chattr", "-R", "+i", str(directory)], capture_output=True)
    else:
        for p in [directory, *directory.rglob("*")]:
            p.chmod(0o555 if p.is_dir() else 0o444)
    try:
        (directory / "probe").write_text("")
    except OSError:
        return True
    (directory / "probe").unlink()
    return False


@pytest.fixture
def read_only(paused: Path) -> Iterator[Path]:
    made = _make_read_only(paused)
    try:
        if not made:
            pytest.skip("no way to make a directory read-only here")
        yield paused
    finally:
        if shutil.which("chattr") is not None and os.geteuid() == 0:
            subprocess.run(["chattr", "-R", "-i", str(paused)], capture_output=True)
        for p in [paused, *paused.rglob("*")]:
            p.chmod(0o755 if p.is_dir() else 0o644)


@pytest.mark.parametrize("extra", [[], ["--device", "cpu"]], ids=["plain", "device"])
def test_a_read_only_run_directory_is_refused_before_anything_is_built(
    read_only: Path, monkeypatch: pytest.MonkeyPatch, extra: list[str]
) -> None:
    from pome_cli.learning.learner import PPOTrainer

    built: list[PPOTrainer] = []
    real_init = PPOTrainer.__init__

    def recording_init(self: PPOTrainer, *args: object, **kwargs: object) -> None:
        built.append(self)
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(PPOTrainer, "__init__", recording_init)
    before = snapshot(read_only)
    assert_one_line_error(pome("run", "--resume", str(read_only), *extra),
                          f"cannot resume {read_only}", "not writable")
    assert snapshot(read_only) == before
    assert built == []  # refused before a trainer (its envs) was made


def test_a_logger_that_cannot_start_closes_the_trainer(
    paused: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pome_cli.cli import run_command
    from pome_cli.learning.learner import PPOTrainer

    closed: list[PPOTrainer] = []
    real_close = PPOTrainer.close

    def recording_close(self: PPOTrainer) -> None:
        closed.append(self)
        real_close(self)

    def full_disk(*args: object, **kwargs: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(PPOTrainer, "close", recording_close)
    monkeypatch.setattr(run_command, "RunLogger", full_disk)
    proc = pome("run", "--resume", str(paused))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    # The resume's own line, then the error's.
    resuming, error = proc.stderr.strip().splitlines()
    assert resuming.startswith(f"resuming {paused} at iteration 8"), proc.stderr
    assert error == (
        f"error: cannot write to run directory {paused} (stopped at step 256): No space left "
        f"on device; free some space, then continue from its last checkpoint: pome run "
        f"--resume {paused}"
    )
    assert len(closed) == 1


# ------------------------------------------------------------------------------ a full disk
def test_a_checkpoint_that_does_not_fit_on_the_disk_is_one_line_and_leaves_no_part(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_save = torch.save

    def fills_the_disk(obj: object, f: object, *args: object, **kwargs: object) -> None:
        f.write(b"PK\x03\x04 partial")  # type: ignore[attr-defined]
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(torch, "save", fills_the_disk)
    run_dir = tmp_path / "run"
    assert_ends_in_one_line_error(
        pome("run", *SMALL, "--run-dir", str(run_dir)),
        f"cannot write to run directory {run_dir} (stopped at step 128)",
        "No space left on device", "no checkpoint was saved yet",
    )
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == []
    monkeypatch.setattr(torch, "save", real_save)
    proc = pome("run", "--resume", str(run_dir))  # what the line says to do
    assert proc.returncode == 0, proc.stderr


@pytest.fixture
def small_disk(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Path]:
    """A tmpfs of ``request.param`` bytes (``16k``), mounted for the test; skipped where this
    process may not mount one."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={request.param}", "tmpfs",
                           str(mount)], capture_output=True) if shutil.which("mount") else None
    if made is None or made.returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root and mount rights)")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


# 16k fills during the start (on TensorBoard's writer thread), 96k at the first checkpoint.
@pytest.mark.parametrize("small_disk", ["16k", "96k"], indirect=True)
def test_a_full_disk_is_one_line(small_disk: Path) -> None:
    run_dir = small_disk / "run"
    proc = run_pome("run", "--preset", "cartpole-ppo", "--total-timesteps", "2048",
                    "--run-dir", str(run_dir))
    assert_ends_in_one_line_error(proc, f"cannot write to run directory {run_dir}",
                                  "No space left on device", f"pome run --resume {run_dir}")
    assert not list(run_dir.rglob("*.tmp")), "no partial file is left"


# --------------------------------------------------------------------- --run-dir and --resume
def test_a_run_dir_on_a_kernel_file_system_says_so(tmp_path: Path) -> None:
    from pome_cli.runs.run_dir import file_system_type

    if file_system_type(Path("/proc")) != "proc":
        pytest.skip("/proc is no proc file system here")
    proc = pome("run", *SMALL, "--run-dir", "/proc/x")
    line = assert_one_line_error(proc, "cannot create run directory /proc/x",
                                 "/proc is on the kernel's proc file system")
    assert "No such file or directory" not in line


def test_a_file_is_called_a_file(tmp_path: Path) -> None:
    file = tmp_path / "afile"
    file.write_text("mine\n")
    assert_one_line_error(pome("run", *SMALL, "--run-dir", str(file)),
                          f"--run-dir {file} is a file, not a directory")
    assert_one_line_error(pome("run", "--resume", str(file)),
                          f"--resume: {file} is a file, not a run directory")
    assert file.read_text() == "mine\n"
