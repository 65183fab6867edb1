"""``pome sweep``: a grid of ``pome run`` runs (presets × envs × seeds) as Ray tasks.

Layout of a sweep directory ``DIR``:

* ``DIR/<preset>/<env>/seed<k>/``: one ordinary run directory of ``pome run`` per run (a
  config file ``exp/alpha005.yaml`` given to ``--presets`` is named by its stem, ``alpha005``);
* ``DIR/sweep.json``: the plan (presets, envs, seeds, total_timesteps, overrides, and each
  config file's path and resolved content, so an edited file is refused like a new plan) and each
  run's state (``pending``, ``running``, ``finished``, ``failed``, ``interrupted``), written
  atomically after every change;
* ``DIR/logs/<preset>/<env>/seed<k>.log``: the output of every attempt of a run;
* ``DIR/.sweep.lock``: held while a ``pome sweep`` drives the directory.

Each Ray task runs one run as a subprocess ``python -m pome_cli run ...`` (a new run) or
``python -m pome_cli run --resume DIR`` (a run directory without ``final.pt``), so signals,
torch threads and crashes stay inside that run. Running the same command again skips the
finished runs, resumes the interrupted ones and reruns the failed ones.

This module imports neither torch nor Ray at import time: Ray workers import it to run
:func:`execute_run`, and ``pome sweep --dry-run`` works without Ray.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shlex
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pome_cli.runs.errors import UserError
from pome_cli.runs.formatting import duration, integer

FORMAT = "pome-sweep-1"
"""The ``format`` tag of ``sweep.json``."""
SWEEP_FILE = "sweep.json"
LOCK_FILE = ".sweep.lock"
LOG_DIR = "logs"
PAPER49 = "paper49"
"""The ``--envs`` shorthand for the paper's 49 Atari games."""
INSTALL_HINT = 'pip install "pome-rl[sweep]"'
STATES = ("pending", "running", "finished", "failed", "interrupted")
INTERRUPTED_CODES = (128 + signal.SIGINT, 128 + signal.SIGTERM)
RESERVED_KEYS = {
    "env.id": "--envs",
    "seed": "--seeds",
    "ppo.total_timesteps": "--total-timesteps",
}
"""Config keys the sweep sets itself; an override of one of them is refused."""
TAIL_LINES = 20
DEFAULT_RAY_CLIENT_PORT = 10001
DEFAULT_GCS_PORT = 6379


# ------------------------------------------------------------------------------ the plan
def split_list(text: str, option: str) -> list[str]:
    """``"a, b,a"`` → ``["a", "b"]`` (order kept, duplicates dropped)."""
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise UserError(f"{option}: expected a comma-separated list, got {text!r}")
    return list(dict.fromkeys(items))


def parse_seeds(text: str) -> list[int]:
    """``"1,2,3"`` → ``[1, 2, 3]``."""
    seeds = []
    for item in split_list(text, "--seeds"):
        try:
            seeds.append(int(item))
        except ValueError:
            raise UserError(f"--seeds: '{item}' is not an integer") from None
    return seeds


@dataclass(frozen=True)
class Plan:
    """What a sweep runs; ``sweep.json`` refuses a second, different plan in its directory."""

    presets: tuple[str, ...]
    envs: tuple[str, ...]
    """Display names of the envs, as in the run directories (``MinAtar-Breakout``)."""
    seeds: tuple[int, ...]
    total_timesteps: int | None
    overrides: tuple[str, ...]
    files: tuple[tuple[str, str, str], ...] = ()
    """``(label, absolute path, resolved content as canonical JSON)`` of each config file."""

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "presets": list(self.presets),
            "envs": list(self.envs),
            "seeds": list(self.seeds),
            "total_timesteps": self.total_timesteps,
            "overrides": list(self.overrides),
        }
        if self.files:  # a plan of presets alone reads as before config files existed
            data["files"] = {label: {"path": path, "config": json.loads(content)}
                             for label, path, content in self.files}
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Plan:
        return cls(
            presets=tuple(data["presets"]),
            envs=tuple(data["envs"]),
            seeds=tuple(int(s) for s in data["seeds"]),
            total_timesteps=data.get("total_timesteps"),
            overrides=tuple(data.get("overrides", ())),
            files=tuple(
                (label, entry["path"], json.dumps(entry["config"], sort_keys=True,
                                                  ensure_ascii=False))
                for label, entry in data.get("files", {}).items()
            ),
        )

    def identity(self) -> tuple[Any, ...]:
        """What makes two plans the same sweep (the order of the lists does not matter)."""
        return (
            sorted(self.presets),
            sorted(self.envs),
            sorted(self.seeds),
            self.total_timesteps,
            list(self.overrides),
            sorted((label, content) for label, _, content in self.files),
        )

    def changed_file(self, newer: Plan) -> str | None:
        """``"PATH (key: a → b)"`` for a config file whose content differs in ``newer``."""
        from pome_cli.runs import config as config_mod

        mine = {label: content for label, _, content in self.files}
        for label, path, content in newer.files:
            if label in mine and mine[label] != content:
                was, now = (config_mod.from_dict(json.loads(c)) for c in (mine[label], content))
                first = (config_mod.diff_lines(was, now) or ["?"])[0]
                return f"{path} ({first})"
        return None

    def describe(self) -> str:
        parts = [
            f"presets {','.join(self.presets)}",
            f"envs {','.join(self.envs)}" if len(self.envs) <= 6 else f"{len(self.envs)} envs",
            f"seeds {','.join(map(str, self.seeds))}",
        ]
        if self.total_timesteps is not None:
            parts.append(f"total_timesteps {self.total_timesteps}")
        if self.overrides:
            parts.append("overrides " + " ".join(self.overrides))
        return "; ".join(parts)


@dataclass(frozen=True)
class RunSpec:
    """One (preset, env, seed) of a plan."""

    preset: str
    env: str
    """The env's display name: the directory level, and the report's row name."""
    env_id: str
    """What ``pome run --env`` gets."""
    seed: int
    total_steps: int
    """Agent steps of the whole run (``num_iterations × batch_size`` of its config)."""
    source: str
    """What ``pome run --preset`` gets: the preset's name, or the config file's absolute path."""

    @property
    def key(self) -> str:
        """``<preset>/<env>/seed<k>``: the run directory relative to the sweep directory."""
        return f"{self.preset}/{self.env}/seed{self.seed}"


def expand_envs(names: list[str]) -> list[str]:
    """The env list with ``paper49`` replaced by the paper's 49 games."""
    from pome_cli.envs.factory import paper_games

    out: list[str] = []
    for name in names:
        out.extend(paper_games() if name.lower() == PAPER49 else [name])
    return out


def check_overrides(overrides: list[str]) -> None:
    """Parses the overrides (bad keys fail here) and refuses the keys the sweep sets."""
    from pome_cli.runs import config as config_mod

    config_mod.parse_overrides(overrides)
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if key in RESERVED_KEYS:
            raise UserError(
                f"override '{item}': the sweep sets {key} itself; use {RESERVED_KEYS[key]}"
            )


def plan_sources(presets: list[str]) -> dict[str, str]:
    """``{label: source}`` of ``--presets``: a preset by name, a config file by its stem.

    Each is loaded (bad presets and files fail here); two items with one label are refused.
    """
    from pome_cli.runs import config as config_mod

    sources: dict[str, str] = {}
    for item in presets:
        config_mod.load_source(item)
        label = config_mod.source_label(item)
        if label in sources:
            raise UserError(
                f"--presets: {sources[label]} and {item} would share the run directories "
                f"'{label}/'; rename one"
            )
        file = config_mod.is_config_file(item)
        sources[label] = str(Path(item).expanduser().resolve()) if file else item
    return sources


def pinned_files(sources: dict[str, str]) -> tuple[tuple[str, str, str], ...]:
    """The plan's ``files``: each config file's label, path and resolved content."""
    from pome_cli.runs import config as config_mod

    return tuple(
        (label, source, config_mod.resolved_content(source))
        for label, source in sources.items()
        if config_mod.is_config_file(source)
    )


def build_plan(
    presets: list[str],
    envs: list[str],
    seeds: list[int],
    total_timesteps: int | None,
    overrides: list[str],
) -> tuple[Plan, list[RunSpec]]:
    """Validates everything that can be checked without running, and lists the runs.

    Unknown presets or envs, bad override keys or values, and configs that do not validate
    (e.g. a budget smaller than one rollout) raise :class:`UserError`.
    """
    from pome_cli.envs.factory import resolve_env
    from pome_cli.runs import config as config_mod

    sources = plan_sources(presets)
    check_overrides(overrides)
    if total_timesteps is not None and total_timesteps < 1:
        raise UserError(f"--total-timesteps must be >= 1, got {total_timesteps}")
    specs: dict[str, Any] = {}
    for name in expand_envs(envs):
        spec = resolve_env(name)
        specs.setdefault(spec.display, spec)
    options: dict[str, Any] = {}
    if total_timesteps is not None:
        options["ppo.total_timesteps"] = total_timesteps
    runs: list[RunSpec] = []
    for label, source in sources.items():
        for display, spec in specs.items():
            try:
                cfg = config_mod.resolve(source, overrides, {**options, "env.id": spec.name})
            except UserError as exc:
                raise UserError(f"preset {label} on {display}: {exc}") from None
            steps = cfg.num_iterations * cfg.batch_size
            runs.extend(RunSpec(label, display, spec.name, seed, steps, source) for seed in seeds)
    plan = Plan(tuple(sources), tuple(specs), tuple(seeds), total_timesteps, tuple(overrides),
                pinned_files(sources))
    return plan, runs


# ------------------------------------------------------------------- reading run dirs
def read_last_row(path: Path, chunk: int = 16384) -> dict[str, str] | None:
    """The last complete row of a CSV file as a dict (reads only its head and tail)."""
    try:
        with Path(path).open("rb") as f:
            header = f.readline().decode(errors="replace").strip().split(",")
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - chunk))
            lines = f.read().decode(errors="replace").split("\n")
    except OSError:
        return None
    # The text after the last newline may be a row still being written: skip it.
    for line in reversed(lines[:-1]):
        values = line.strip().split(",")
        if len(values) == len(header) and values != header:
            return dict(zip(header, values, strict=True))
    return None


def run_progress(run_dir: Path) -> tuple[int, float]:
    """``(global_step, SPS)`` of a run's last logged iteration; ``(0, nan)`` before one."""
    row = read_last_row(Path(run_dir) / "metrics.csv")
    if row is None:
        return 0, float("nan")
    try:
        return int(float(row["global_step"])), float(row.get("charts/SPS", "nan"))
    except (KeyError, ValueError):
        return 0, float("nan")


def _final_path(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoints" / "final.pt"


def _is_run_dir(run_dir: Path) -> bool:
    return (Path(run_dir) / "config.yaml").is_file()


# --------------------------------------------------------------- one run (a Ray task)
def _child_setup() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Lets the run see SIGINT/SIGTERM, and (Linux) get SIGTERM if its Ray worker dies.

    Ray workers block SIGINT, and a child inherits the signal mask: unblocked here, so that
    stopping a run with SIGINT writes its latest.pt. On its parent's death a run gets
    SIGTERM, so it checkpoints and stops rather than running on as an orphan.
    """
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
    if _LIBC is not None:
        _LIBC.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


def _load_libc() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


_LIBC = _load_libc()


def last_error_line(text: str) -> str:
    """The line of a run's output that says why it failed (its last non-empty line)."""
    for line in reversed(text.splitlines()):
        if line.strip():
            return line.strip()
    return ""


def classify_exit(code: int, finished: bool, output: str) -> tuple[str, str | None]:
    """``(state, error)`` of an attempt from its exit code and whether final.pt exists."""
    if code == 0 and finished:
        return "finished", None
    if code == 0:
        return "failed", "the run exited 0 without writing checkpoints/final.pt"
    if code in INTERRUPTED_CODES:
        return "interrupted", f"stopped by {signal.Signals(code - 128).name}"
    if code < 0:
        return "failed", f"killed by {signal.Signals(-code).name}"
    return "failed", last_error_line(output) or f"exit code {code}"


def execute_run(job: dict[str, Any]) -> dict[str, Any]:
    """Runs (or resumes) one run as a subprocess and says how it ended.

    ``job``: ``run_dir`` and ``log`` (absolute paths), ``new`` and ``resume`` (the two
    commands). A run directory with ``final.pt`` is not touched; one with ``config.yaml`` is
    resumed; otherwise the run starts anew. A ``KeyboardInterrupt`` (``ray.cancel``) stops
    the run with SIGINT, which writes ``latest.pt``.
    """
    run_dir, log = Path(job["run_dir"]), Path(job["log"])
    started = time.time()
    if _final_path(run_dir).exists():
        steps, sps = run_progress(run_dir)
        return _result("finished", None, "skip", 0, steps, sps, "", started)
    action = "resume" if _is_run_dir(run_dir) else "new"
    cmd = job[action]
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as f:
        f.write(f"==== {time.strftime('%Y-%m-%d %H:%M:%S')} {shlex.join(cmd)}\n".encode())
        f.flush()
        offset = f.tell()
        code = _run_subprocess(cmd, f)
    with log.open("rb") as f:
        f.seek(offset)
        output = f.read()[-16384:].decode(errors="replace")
    state, error = classify_exit(code, _final_path(run_dir).exists(), output)
    steps, sps = run_progress(run_dir)
    tail = "\n".join(output.splitlines()[-TAIL_LINES:])
    return _result(state, error, action, code, steps, sps, tail, started)


def _run_subprocess(cmd: list[str], log: Any) -> int:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
        preexec_fn=_child_setup if os.name == "posix" else None,
    )
    try:
        # Short waits, not one blocking wait: ray.cancel raises KeyboardInterrupt in this
        # thread between bytecodes, which a blocking waitpid would never reach.
        while True:
            with contextlib.suppress(subprocess.TimeoutExpired):
                return proc.wait(timeout=0.5)
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()


def _result(state: str, error: str | None, action: str, code: int, steps: int, sps: float,
            tail: str, started: float) -> dict[str, Any]:
    return {
        "state": state, "error": error, "action": action, "returncode": code,
        "steps": steps, "sps": None if math.isnan(sps) else sps, "tail": tail,
        "wall_s": round(time.time() - started, 3), "host": socket.gethostname(),
    }


def run_commands(spec: RunSpec, run_dir: Path, extra: list[str], overrides: list[str],
                 total_timesteps: int | None, device: str) -> dict[str, list[str]]:
    """The ``pome run`` command lines of a run: to start it, and to resume it."""
    base = [sys.executable, "-m", "pome_cli", "run"]
    new = [*base, "--preset", spec.source, "--env", spec.env_id, "--seed", str(spec.seed),
           "--run-dir", str(run_dir), "--device", device]
    if total_timesteps is not None:
        new += ["--total-timesteps", str(total_timesteps)]
    return {"new": [*new, *extra, *overrides],
            "resume": [*base, "--resume", str(run_dir), "--device", device]}


def thread_overrides(cpus_per_run: float, overrides: list[str]) -> list[str]:
    """``torch_threads`` and ``env.num_threads`` = the run's CPUs, unless overridden."""
    threads = max(1, int(cpus_per_run))
    given = {item.split("=", 1)[0].strip() for item in overrides}
    return [f"{key}={threads}" for key in ("torch_threads", "env.num_threads")
            if key not in given]


# ------------------------------------------------------------------------ sweep.json
def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


class SweepRecord:
    """``sweep.json``: the plan and the state of each run, saved atomically."""

    def __init__(self, out: Path, plan: Plan, runs: dict[str, dict[str, Any]],
                 created: str) -> None:
        self.out = out
        self.plan = plan
        self.runs = runs
        self.created = created

    @property
    def path(self) -> Path:
        return self.out / SWEEP_FILE

    @staticmethod
    def read(out: Path) -> dict[str, Any] | None:
        """The parsed ``sweep.json`` of ``out``, or ``None`` when there is none."""
        path = Path(out) / SWEEP_FILE
        if not path.exists():
            return None
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"cannot read {path}: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT or "plan" not in data:
            raise UserError(f"{path} is not a pome sweep file (format '{FORMAT}')")
        return data

    @classmethod
    def open(cls, out: Path, plan: Plan, specs: list[RunSpec]) -> SweepRecord:
        """The record of ``out`` for ``plan``, its states checked against the run dirs.

        :class:`UserError` if ``out`` holds another plan's sweep or is a run directory.
        """
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise UserError(f"--out {out} is not a directory")
        if _is_run_dir(out):
            raise UserError(f"--out {out} is a run directory of 'pome run', not a sweep's")
        data = cls.read(out)
        if data is not None:
            try:
                theirs = Plan.from_dict(data["plan"])
            except (KeyError, TypeError, ValueError):
                raise UserError(f"{out / SWEEP_FILE} has no readable plan") from None
            changed = theirs.changed_file(plan)
            if changed is not None:
                raise UserError(
                    f"config file {changed} changed since the sweep in {out} started; "
                    "restore it, or choose another --out"
                )
            if theirs.identity() != plan.identity():
                raise UserError(
                    f"{out} belongs to a different sweep plan ({theirs.describe()}); "
                    "rerun that plan's command, or choose another --out"
                )
        old = data["runs"] if data is not None else {}
        runs = {spec.key: reconcile(out / spec.key, spec, old.get(spec.key)) for spec in specs}
        created = data.get("created", _now()) if data is not None else _now()
        return cls(out, plan, runs, created)

    def save(self) -> None:
        from pome_cli.runs.checkpoint import atomic_write_text

        payload = {
            "format": FORMAT,
            "plan": self.plan.to_dict(),
            "created": self.created,
            "updated": _now(),
            "runs": self.runs,
        }
        atomic_write_text(self.path, json.dumps(payload, indent=2) + "\n")

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(STATES, 0)
        for run in self.runs.values():
            out[run["state"]] += 1
        return out


def reconcile(run_dir: Path, spec: RunSpec, old: dict[str, Any] | None) -> dict[str, Any]:
    """A run's entry of ``sweep.json``, made to agree with what its directory holds."""
    entry = {
        "preset": spec.preset, "env": spec.env, "seed": spec.seed, "dir": spec.key,
        "state": "pending", "action": None, "attempts": 0, "steps": 0,
        "total_steps": spec.total_steps, "sps": None, "error": None,
        "started": None, "ended": None,
    }
    if old:
        entry.update({k: v for k, v in old.items() if k in entry and k != "total_steps"})
    steps, _ = run_progress(run_dir)
    entry["steps"] = steps
    if _final_path(run_dir).exists():
        entry["state"] = "finished"
        entry["error"] = None
    elif entry["state"] in ("running", "finished"):
        # A driver that died, or a final.pt deleted: the run continues from latest.pt.
        entry["state"] = "interrupted" if _is_run_dir(run_dir) else "pending"
    elif entry["state"] == "interrupted" and not _is_run_dir(run_dir):
        entry["state"] = "pending"
    return entry


@contextlib.contextmanager
def sweep_lock(out: Path) -> Iterator[None]:
    """Holds ``out/.sweep.lock``; :class:`UserError` if another ``pome sweep`` holds it."""
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    with (out / LOCK_FILE).open("a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"another 'pome sweep' is running on {out}") from None
        try:
            f.seek(0)
            f.truncate()
            f.write(f"{os.getpid()}@{socket.gethostname()}\n")
            f.flush()
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def is_locked(out: Path) -> bool:
    """Whether a ``pome sweep`` is driving ``out`` now."""
    import fcntl

    path = Path(out) / LOCK_FILE
    if not path.exists():
        return False
    with path.open("a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
        return False


# ------------------------------------------------------------------------------- Ray
def import_ray() -> Any:
    """The ``ray`` module, or :class:`UserError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError(f"pome sweep needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def parse_address(address: str) -> tuple[str, int] | None:
    """``(host, port)`` to probe for a Ray address; ``None`` for ``auto``."""
    if address == "auto":
        return None
    rest, default = address, DEFAULT_GCS_PORT
    if rest.startswith("ray://"):
        rest, default = rest[len("ray://"):], DEFAULT_RAY_CLIENT_PORT
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, str(default)
    host = host.strip("[]")
    if not host or not port.isdigit():
        raise UserError(
            f"--address {address!r}: expected 'auto', HOST:PORT or ray://HOST:PORT"
        )
    return host, int(port)


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """A TCP connection to the address, so a dead one fails in seconds, not minutes."""
    target = parse_address(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=timeout):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise UserError(
            f"cannot reach the Ray cluster at {address} ({reason}); start one with "
            "'ray start --head', or leave out --address for a local Ray"
        ) from None


@contextlib.contextmanager
def ray_session(address: str | None) -> Iterator[str]:
    """Connects to Ray (a new local instance without ``address``); yields a description.

    A Ray already initialised in this process is used as it is and left running.
    """
    ray = import_ray()
    if ray.is_initialized():
        yield "the Ray instance of this process"
        return
    try:
        if address is None:
            ray.init(address="local", num_cpus=os.cpu_count() or 1, include_dashboard=False,
                     log_to_driver=False, logging_level=logging.WARNING)
            where = "a local Ray"
        else:
            check_reachable(address)
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
            where = f"the Ray cluster at {address}"
    except UserError:
        raise
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError, gRPC errors...
        target = address or "a local Ray"
        raise UserError(f"cannot start or reach {target}: {last_error_line(str(exc))}") from None
    try:
        yield where
    finally:
        ray.shutdown()


def concurrency(ray: Any, cpus_per_run: float, gpus_per_run: float,
                max_concurrent: int | None) -> int:
    """How many runs to keep in flight: what fits the cluster, at most ``max_concurrent``."""
    resources = ray.cluster_resources()
    slots = int(resources.get("CPU", 0) // cpus_per_run)
    if gpus_per_run > 0:
        slots = min(slots, int(resources.get("GPU", 0) // gpus_per_run))
    if slots < 1:
        raise UserError(
            f"no run fits the cluster: each needs {cpus_per_run:g} CPUs and {gpus_per_run:g} "
            f"GPUs, the cluster has {resources.get('CPU', 0):g} CPUs and "
            f"{resources.get('GPU', 0):g} GPUs"
        )
    return min(slots, max_concurrent) if max_concurrent else slots


# -------------------------------------------------------------------------- progress


class SweepProgress:
    """Runs done / running / failed / left, aggregate SPS and ETA: a rich bar, or lines."""

    def __init__(self, total_runs: int, *, interval: float = 10.0) -> None:
        from rich.console import Console

        self.console = Console(stderr=True)
        self.interactive = self.console.is_terminal
        self.interval = interval
        self._last_line = 0.0
        self._progress: Any = None
        if self.interactive:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

            self._progress = Progress(
                TextColumn("[bold]sweep"), BarColumn(), MofNCompleteColumn(),
                TextColumn("runs done | {task.fields[status]}"), console=self.console,
            )
            self._task = self._progress.add_task("sweep", total=total_runs, status="")

    def __enter__(self) -> SweepProgress:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.stop()

    def event(self, message: str) -> None:
        """One line about one run (finished, failed, ...)."""
        if self._progress is not None:
            self._progress.console.print(message, markup=False, highlight=False)
        else:
            print(message, file=sys.stderr, flush=True)

    def update(self, counts: dict[str, int], sps: float, eta: float, *,
               force: bool = False) -> None:
        left = counts["pending"] + counts["interrupted"]
        status = (f"running {counts['running']} | failed {counts['failed']} | left {left} | "
                  f"{sps:,.0f} SPS | ETA {duration(eta)}")
        if self._progress is not None:
            self._progress.update(self._task, completed=counts["finished"], status=status)
            return
        now = time.monotonic()
        if force or now - self._last_line >= self.interval:
            self._last_line = now
            print(f"[sweep] done {counts['finished']} | {status}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------ the driver
@dataclass
class SweepOptions:
    """How to run the plan (not part of it: these may change between invocations)."""

    out: Path
    address: str | None = None
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    max_concurrent: int | None = None
    sps: float | None = None
    """Per-run SPS for the dry run's estimate (default: measured from finished runs)."""


def check_options(opts: SweepOptions) -> None:
    if opts.cpus_per_run <= 0:
        raise UserError(f"--cpus-per-run must be > 0, got {opts.cpus_per_run:g}")
    if opts.gpus_per_run < 0:
        raise UserError(f"--gpus-per-run must be >= 0, got {opts.gpus_per_run:g}")
    if opts.max_concurrent is not None and opts.max_concurrent < 1:
        raise UserError(f"--max-concurrent must be >= 1, got {opts.max_concurrent}")
    if opts.sps is not None and opts.sps <= 0:
        raise UserError(f"--sps must be > 0, got {opts.sps:g}")
    if opts.address is not None:
        parse_address(opts.address)




def _count(n: float, noun: str) -> str:
    """``_count(1, "env")`` → ``"1 env"``, ``_count(2, "env")`` → ``"2 envs"``."""
    return f"{n:g} {noun}" + ("" if n == 1 else "s")


def _steps_left(record: SweepRecord) -> int:
    return sum(max(0, r["total_steps"] - r["steps"]) for r in record.runs.values()
               if r["state"] != "finished")


def summary_line(record: SweepRecord, specs: list[RunSpec]) -> str:
    """Two lines: the plan's size, and what is finished, to resume and to start."""
    plan = record.plan
    total = sum(spec.total_steps for spec in specs)
    c = record.counts()
    resume = sum(1 for r in record.runs.values()
                 if r["state"] != "finished" and _is_run_dir(record.out / r["dir"]))
    start = len(specs) - c["finished"] - resume
    rerun = f" ({c['failed']} of them failed before: rerun)" if c["failed"] else ""
    return (
        f"sweep {record.out}: {len(specs)} runs = {_count(len(plan.presets), 'preset')} × "
        f"{_count(len(plan.envs), 'env')} × {_count(len(plan.seeds), 'seed')}, "
        f"{integer(total)} agent steps\n"
        f"  {c['finished']} finished, {resume} to resume, {start} to start{rerun}; "
        f"{integer(_steps_left(record))} steps left"
    )


def measured_sps(record: SweepRecord) -> list[float]:
    """Per-run SPS of the finished and interrupted runs recorded in ``sweep.json``."""
    return [float(r["sps"]) for r in record.runs.values()
            if r.get("sps") and r["state"] in ("finished", "interrupted")]


def dry_run(record: SweepRecord, specs: list[RunSpec], opts: SweepOptions) -> str:
    """The text of ``pome sweep --dry-run``: the plan, what is left, and a time estimate."""
    lines = [summary_line(record, specs), "", f"  {'preset':<22}{'runs':>6}{'steps/run':>14}"
             f"{'steps':>18}"]
    for preset in record.plan.presets:
        mine = [s for s in specs if s.preset == preset]
        per_run = sorted({s.total_steps for s in mine})
        per = integer(per_run[0]) if len(per_run) == 1 else "varies"
        lines.append(f"  {preset:<22}{len(mine):>6}{per:>14}"
                     f"{integer(sum(s.total_steps for s in mine)):>18}")
    measured = measured_sps(record)
    if opts.sps is not None:
        per_run_sps, source = opts.sps, "given by --sps"
    elif measured:
        per_run_sps = statistics.median(measured)
        source = f"median measured over {len(measured)} runs of this sweep"
    else:
        per_run_sps, source = None, ""
    if opts.max_concurrent is not None:
        slots, slots_note = opts.max_concurrent, "--max-concurrent"
    elif opts.address is None:
        cpus = os.cpu_count() or 1
        slots = max(1, int(cpus // opts.cpus_per_run))
        slots_note = f"{cpus} local CPUs / {opts.cpus_per_run:g} per run"
    else:
        slots, slots_note = 1, "cluster size unknown in a dry run; give --max-concurrent"
    lines.append("")
    left = _steps_left(record)
    if per_run_sps is None:
        lines.append("  time: unknown (give --sps, or run part of the sweep first)")
    else:
        agg = per_run_sps * slots
        lines.append(
            f"  time: {integer(left)} steps at {per_run_sps:,.0f} SPS per run ({source}) × "
            f"{slots} concurrent runs ({slots_note}) = {agg:,.0f} SPS: about "
            f"{duration(left / agg)}"
        )
    lines.append("  dry run: nothing was started or written")
    return "\n".join(lines)


class SweepDriver:
    """Keeps up to ``max_concurrent`` runs in flight as Ray tasks and records their states."""

    SAVE_EVERY = 15.0

    def __init__(self, record: SweepRecord, specs: list[RunSpec], jobs: dict[str, dict],
                 submit: Callable[[dict[str, Any]], Any], ray: Any, max_concurrent: int,
                 progress: SweepProgress) -> None:
        self.record = record
        self.specs = specs
        self.jobs = jobs
        self.submit = submit
        self.ray = ray
        self.max_concurrent = max_concurrent
        self.progress = progress
        self.inflight: dict[Any, str] = {}
        self.live: dict[str, tuple[int, float]] = {}
        self._last_save = 0.0

    def run(self) -> None:
        """Runs every run that is not finished; returns when none is left in flight."""
        queue = [s.key for s in self.specs if self.record.runs[s.key]["state"] != "finished"]
        while queue or self.inflight:
            while queue and len(self.inflight) < self.max_concurrent:
                self._start(queue.pop(0))
            refs = list(self.inflight)
            if not refs:
                continue
            ready, rest = self.ray.wait(refs, num_returns=1, timeout=1.0)
            if ready and rest:
                more, _ = self.ray.wait(rest, num_returns=len(rest), timeout=0)
                ready += more
            for ref in ready:
                self._finish(self.inflight.pop(ref), ref)
            self._poll()

    def _start(self, key: str) -> None:
        entry = self.record.runs[key]
        run_dir = self.record.out / key
        if _final_path(run_dir).exists():
            entry.update(state="finished", error=None, steps=run_progress(run_dir)[0])
            return
        entry.update(state="running", started=_now(), ended=None,
                     attempts=int(entry.get("attempts") or 0) + 1,
                     action="resume" if _is_run_dir(run_dir) else "new")
        self.inflight[self.submit(self.jobs[key])] = key
        self.progress.event(f"start  {key} ({entry['action']})")
        self.record.save()

    def _finish(self, key: str, ref: Any) -> None:
        entry = self.record.runs[key]
        try:
            result = self.ray.get(ref)
        except Exception as exc:  # Ray errors: the worker died, the task was cancelled
            name = type(exc).__name__
            state = "interrupted" if "Cancel" in name else "failed"
            result = {"state": state, "error": f"{name}: {last_error_line(str(exc))}",
                      "steps": run_progress(self.record.out / key)[0], "sps": None}
        self.live.pop(key, None)
        entry.update(state=result["state"], error=result.get("error"), ended=_now(),
                     steps=result.get("steps", entry["steps"]))
        if result.get("sps"):
            entry["sps"] = result["sps"]
        if result.get("action") == "skip":
            entry["attempts"] = max(0, int(entry["attempts"]) - 1)
        self.record.save()
        steps = f"{integer(entry['steps'])}/{integer(entry['total_steps'])} steps"
        if entry["state"] == "finished":
            self.progress.event(f"done   {key} ({steps}, {result.get('wall_s', 0):.1f}s)")
        elif entry["state"] == "interrupted":
            self.progress.event(f"stopped {key} at {steps}")
        else:
            self.progress.event(f"FAILED {key} at {steps}: {entry['error']}")

    def _poll(self, force: bool = False) -> None:
        for key in self.inflight.values():
            steps, sps = run_progress(self.record.out / key)
            self.live[key] = (steps, sps)
            self.record.runs[key]["steps"] = steps
        agg = sum(sps for _, sps in self.live.values() if math.isfinite(sps))
        eta = _steps_left(self.record) / agg if agg > 0 else float("nan")
        self.progress.update(self.record.counts(), agg, eta, force=force)
        if time.monotonic() - self._last_save >= self.SAVE_EVERY:
            self._last_save = time.monotonic()
            self.record.save()

    def stop(self, timeout: float = 60.0) -> None:
        """Cancels the runs in flight (each writes latest.pt) and records them as stopped."""
        refs = list(self.inflight)
        for ref in refs:
            with contextlib.suppress(Exception):
                self.ray.cancel(ref)
        with contextlib.suppress(Exception):
            self.ray.wait(refs, num_returns=len(refs), timeout=timeout)
        for ref in refs:
            key = self.inflight.pop(ref)
            entry = self.record.runs[key]
            run_dir = self.record.out / key
            done = _final_path(run_dir).exists()
            entry.update(state="finished" if done else "interrupted", ended=_now(),
                         steps=run_progress(run_dir)[0], error=None if done else "stopped")
        self.record.save()


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[list[int]]:
    """SIGTERM raises KeyboardInterrupt in the driver, too; yields [the signal seen]."""
    seen = [int(signal.SIGINT)]
    if threading.current_thread() is not threading.main_thread():
        yield seen
        return

    def handler(signum: int, frame: Any) -> None:
        seen[0] = signum
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield seen
    finally:
        signal.signal(signal.SIGTERM, old)


def run_sweep(
    presets: list[str],
    envs: list[str],
    seeds: list[int],
    total_timesteps: int | None,
    overrides: list[str],
    opts: SweepOptions,
    *,
    dry: bool = False,
) -> int:
    """``pome sweep``: validates, then runs (or, ``dry``, describes) the plan.

    Returns 0 when every run is finished, 1 when some failed, 130/143 when interrupted.
    """
    check_options(opts)
    plan, specs = build_plan(presets, envs, seeds, total_timesteps, overrides)
    out = opts.out.expanduser().resolve()
    opts.out = out
    if dry:
        print(dry_run(SweepRecord.open(out, plan, specs), specs, opts))
        return 0
    ray = import_ray()
    SweepRecord.open(out, plan, specs)  # a different plan fails before anything is written
    if opts.address is not None:
        check_reachable(opts.address)
    with sweep_lock(out):
        record = SweepRecord.open(out, plan, specs)
        print(summary_line(record, specs), flush=True)
        if all(r["state"] == "finished" for r in record.runs.values()):
            record.save()
            print(f"all {len(specs)} runs are finished; nothing to start. "
                  f"Report: pome report {out}")
            return 0
        device = "cuda" if opts.gpus_per_run > 0 else "cpu"
        extra = thread_overrides(opts.cpus_per_run, overrides)
        jobs = {
            spec.key: {
                "run_dir": str(out / spec.key),
                "log": str(out / LOG_DIR / f"{spec.key}.log"),
                **run_commands(spec, out / spec.key, extra, overrides, total_timesteps, device),
            }
            for spec in specs
        }
        with ray_session(opts.address) as where:
            slots = concurrency(ray, opts.cpus_per_run, opts.gpus_per_run, opts.max_concurrent)
            resources = ray.cluster_resources()
            print(f"Ray: {where} ({_count(resources.get('CPU', 0), 'CPU')}, "
                  f"{_count(resources.get('GPU', 0), 'GPU')}); up to "
                  f"{_count(slots, 'run')} at a time, {_count(opts.cpus_per_run, 'CPU')} and "
                  f"{_count(opts.gpus_per_run, 'GPU')} each", flush=True)
            remote = ray.remote(execute_run).options(
                num_cpus=opts.cpus_per_run, num_gpus=opts.gpus_per_run, max_retries=0
            )
            record.save()
            with SweepProgress(len(specs)) as progress, _sigterm_as_interrupt() as seen:
                driver = SweepDriver(record, specs, jobs, remote.remote, ray, slots, progress)
                started = time.monotonic()
                try:
                    driver.run()
                except KeyboardInterrupt:
                    progress.event("stopping the runs in flight (each writes latest.pt)...")
                    driver.stop()
                    print(f"interrupted: rerun the same command to continue the sweep in {out}",
                          file=sys.stderr)
                    return 128 + seen[0]
                driver._poll(force=True)
        return _final_report(record, time.monotonic() - started)


def _final_report(record: SweepRecord, elapsed: float) -> int:
    c = record.counts()
    print(f"sweep {record.out}: {c['finished']} finished, {c['failed']} failed, "
          f"{c['pending'] + c['interrupted']} left ({duration(elapsed)})")
    failed = [(k, r) for k, r in record.runs.items() if r["state"] == "failed"]
    for key, entry in failed:
        print(f"  failed: {key}: {entry['error']} (log: {record.out / LOG_DIR / key}.log)")
    if failed:
        print("rerun the same command to retry the failed runs")
        return 1
    print(f"report: pome report {record.out}")
    return 0
