"""One attempt at one run, as a Ray task: ``pome run`` in a subprocess, its output appended
to the run's log.

The task (:func:`execute_run`) runs on a Ray worker: it waits until no process of a previous
attempt holds the log (see :func:`hold_log`), decides whether to start the run anew or
resume it, writes the attempt's header line to the log, and runs the command with the child
set up to see SIGINT/SIGTERM and, on Linux, to get SIGTERM when its worker dies. The
driver stops a run in two ways, either enough: it writes the job's ``stop_file`` (polled
every half second) and it calls ``ray.cancel`` (a ``KeyboardInterrupt`` here). Either way the
run gets SIGINT, which writes ``latest.pt``, and up to :data:`STOP_WAIT` seconds to exit; a
second interrupt does not cut that wait short (the Ray worker's exit would kill the run before
its checkpoint is written). libc is loaded on the first attempt, not when this module is
imported.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

from pome_cli.experiments.sweep.outcome import classify_exit
from pome_cli.runs.layout import RunLayout
from pome_cli.runs.run_state import run_progress

TAIL_LINES = 20
"""Lines of the attempt's output that the task returns."""
OUTPUT_BYTES = 16384
"""How much of the attempt's output is read back to find its error."""
PREVIOUS_ATTEMPT_WAIT = 300.0
"""Seconds an attempt waits for a previous attempt's process to let go of the log."""
STOP_WAIT = 120.0
"""Seconds a stopped run gets to write ``latest.pt`` and exit before it is killed."""
PR_SET_PDEATHSIG = 1


@functools.cache
def libc() -> Any:
    """The C library (for ``prctl``), or ``None`` off Linux or where it cannot be loaded."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _child_setup(lib: Any) -> None:  # pragma: no cover - runs in the child before exec
    """Lets the run see SIGINT/SIGTERM, and (Linux) get SIGTERM if its Ray worker dies.

    Ray workers block SIGINT, and a child inherits the signal mask: unblocked here, so that
    stopping a run with SIGINT writes its latest.pt. On its parent's death a run gets
    SIGTERM, so it checkpoints and stops rather than running on as an orphan. ``lib`` is
    loaded in the parent: nothing is loaded between fork and exec.
    """
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
    if lib is not None:
        lib.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))


def hold_log(log: IO[bytes], timeout: float = PREVIOUS_ATTEMPT_WAIT) -> bool:
    """Takes an exclusive ``flock`` on the open log; ``False`` if not within ``timeout`` s.

    The attempt's ``pome run`` inherits the log as its stdout, and with it the lock: so the
    lock is held as long as any process of the attempt lives, even after its Ray worker
    died (the orphan gets SIGTERM and writes ``latest.pt`` first). A retry waits here
    rather than resume a run that another process still trains.
    """
    import fcntl

    deadline = time.monotonic() + timeout
    while True:
        try:
            fcntl.flock(log, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(min(0.5, timeout))


def attempt_header(cmd: list[str], attempt: int, attempts: int, previous: str | None) -> str:
    """The log line that opens an attempt: when, which attempt, why, and the command."""
    why = f" (attempt {attempt - 1} ended: {previous})" if previous else ""
    return (f"==== {time.strftime('%Y-%m-%d %H:%M:%S')} attempt {attempt} of {attempts}{why}: "
            f"{shlex.join(cmd)}\n")


def execute_run(job: dict[str, Any]) -> dict[str, Any]:
    """Runs (or resumes) one run as a subprocess and says how it ended.

    ``job``: ``run_dir`` and ``log`` (absolute paths), ``new`` and ``resume`` (the two
    commands), ``stop_file`` (optional: the path whose existence stops the run; a stale one
    from an earlier sweep is removed before the run starts), and ``attempt``, ``attempts``
    and ``previous`` (this attempt's number, the most there will be, and how the one before
    ended) for the log's header. A run directory
    with its final checkpoint is not touched; one with its config is resumed (from
    ``latest.pt``, or from the start when there is none yet); otherwise the run starts anew.
    An attempt that wrote the final checkpoint is ``finished`` whatever its exit code; its
    code and last error are returned all the same (see :func:`classify_exit`).
    """
    run_dir, log = Path(job["run_dir"]), Path(job["log"])
    layout = RunLayout(run_dir)
    started = time.time()
    if layout.is_finished():
        return _result("finished", None, "skip", 0, run_dir, "", started)
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as f:
        if not hold_log(f):
            error = f"a previous attempt's process still holds {log}"
            return _result("failed", error, "wait", None, run_dir, "", started)
        if layout.is_finished():  # the process that held the log finished the run
            return _result("finished", None, "skip", 0, run_dir, "", started)
        stop_file = Path(job["stop_file"]) if job.get("stop_file") else None
        if stop_file is not None:
            stop_file.unlink(missing_ok=True)  # a request of an earlier, stopped sweep
        action = "resume" if layout.is_run_dir() else "new"
        cmd = job[action]
        header = attempt_header(cmd, int(job.get("attempt", 1)), int(job.get("attempts", 1)),
                                job.get("previous"))
        f.write((("\n" if _ends_mid_line(log) else "") + header).encode())
        f.flush()
        offset = f.tell()
        code = _run_subprocess(cmd, f, stop_file)
    with log.open("rb") as f:
        f.seek(offset)
        output = f.read()[-OUTPUT_BYTES:].decode(errors="replace")
    state, error = classify_exit(code, layout.is_finished(), output)
    tail = "\n".join(output.splitlines()[-TAIL_LINES:])
    return _result(state, error, action, code, run_dir, tail, started)


def _ends_mid_line(path: Path) -> bool:
    """Whether a file ends without a newline (a killed attempt's last, unfinished line)."""
    with path.open("rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() == 0:
            return False
        f.seek(-1, os.SEEK_END)
        return f.read(1) != b"\n"


def _run_subprocess(cmd: list[str], log: IO[bytes], stop_file: Path | None = None) -> int:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    setup = functools.partial(_child_setup, libc()) if os.name == "posix" else None
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
        preexec_fn=setup,
    )
    try:
        # Short waits, not one blocking wait: ray.cancel raises KeyboardInterrupt in this
        # thread between bytecodes, which a blocking waitpid would never reach; and the stop
        # file is looked for between them.
        while True:
            with contextlib.suppress(subprocess.TimeoutExpired):
                return proc.wait(timeout=0.5)
            if stop_file is not None and stop_file.exists():
                return stop_process(proc)
    except KeyboardInterrupt:
        return stop_process(proc)


def stop_process(proc: subprocess.Popen[bytes], timeout: float = STOP_WAIT) -> int:
    """SIGINT (a run writes ``latest.pt`` and exits), then up to ``timeout`` s for it to
    exit, killed after that; further interrupts meanwhile are ignored. Its exit code."""
    proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout
    while True:
        try:
            return proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()
        except KeyboardInterrupt:
            continue


def _result(state: str, error: str | None, action: str, code: int | None, run_dir: Path,
            tail: str, started: float) -> dict[str, Any]:
    steps, sps = run_progress(run_dir)
    return {
        "state": state, "error": error, "action": action, "returncode": code,
        "steps": steps, "sps": None if math.isnan(sps) else sps, "tail": tail,
        "wall_s": round(time.time() - started, 3), "host": socket.gethostname(),
    }
