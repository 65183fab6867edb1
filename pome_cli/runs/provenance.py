"""What code and machine a run ran on: its ``provenance.json``.

The file (:attr:`~pome_cli.runs.layout.RunLayout.provenance`) holds ``{"format": 1,
"segments": [...]}``, one segment per start of the run, in order: the first start and each
``--resume``. A segment covers the steps from its ``start_step`` to the next segment's (or the
run's end); a first segment that starts after step 0 means the steps before it were run by a
version that kept no record. Each segment records:

* ``start_step`` and ``started_at`` (UTC, ISO 8601);
* ``commit`` and ``dirty``: the git commit of the checkout that the imported ``pome_cli``
  lives in (its ``__init__.py`` tracked there), and whether a tracked file differs from it
  (``git status --untracked-files=no``); both ``null`` where there is no such checkout, git is
  absent or fails;
* ``pome_rl``: the installed version of pome-rl (``importlib.metadata``; ``"not installed"``);
* ``python`` and ``packages``: the version of each of :data:`PACKAGES` that the process had
  imported when the segment started, or :data:`NOT_IMPORTED`;
* ``cpu``: the CPU model (``/proc/cpuinfo``'s ``model name``, else ``platform.processor()``);
* ``device``: ``cpu``, or ``cuda:N (card name)``.

Everything here is a function of its arguments (the package directory, the modules, the
files it reads); nothing is cached. Collecting never fails a run: git that is missing, slow
or refuses leaves the commit ``null``.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

from pome_cli.runs.errors import UserError
from pome_cli.runs.layout import RunLayout

FORMAT = 1
"""The file's ``format``; a file with another one is read as unreadable."""

PACKAGES = {
    "torch": "torch",
    "gymnasium": "gymnasium",
    "ale-py": "ale_py",
    "mujoco": "mujoco",
    "minatar": "minatar",
}
"""The packages whose versions a segment records: distribution name → module name."""

NOT_IMPORTED = "not imported"
DISTRIBUTION = "pome-rl"
GIT_TIMEOUT_S = 10.0
"""How long one git command may take before the commit is left unrecorded."""


def _git(package_dir: Path, *args: str, git: str) -> str | None:
    """The stdout of ``git -C package_dir ARGS``, or ``None`` when it cannot run or fails."""
    env = {**os.environ, "GIT_OPTIONAL_LOCKS": "0", "LC_ALL": "C"}  # status takes no lock
    try:
        proc = subprocess.run([git, "-C", str(package_dir), *args], capture_output=True,
                              text=True, timeout=GIT_TIMEOUT_S, env=env, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout if proc.returncode == 0 else None


def code_version(package_dir: Path, *, git: str = "git") -> dict[str, Any]:
    """``{"commit", "dirty", "pome_rl"}`` of the code in ``package_dir`` (the directory of
    ``pome_cli``): the commit and dirty flag of the git checkout that tracks its
    ``__init__.py`` (``None`` for both without one), and the installed version of pome-rl."""
    commit: str | None = None
    dirty: bool | None = None
    tracked = _git(package_dir, "ls-files", "--error-unmatch", "--", "__init__.py", git=git)
    if tracked is not None:
        head = _git(package_dir, "rev-parse", "--verify", "HEAD", git=git)
        status = _git(package_dir, "status", "--porcelain", "--untracked-files=no", git=git)
        if head is not None and status is not None:
            commit, dirty = head.strip(), bool(status.strip())
    return {"commit": commit, "dirty": dirty, "pome_rl": installed_version()}


def installed_version(distribution: str = DISTRIBUTION) -> str:
    """The installed version of ``distribution``, or ``"not installed"``."""
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def package_versions(modules: Mapping[str, ModuleType]) -> dict[str, str]:
    """The version of each of :data:`PACKAGES` found in ``modules`` (``sys.modules``): its
    ``__version__``, else its distribution's; :data:`NOT_IMPORTED` for one not there."""
    versions = {}
    for distribution, module_name in PACKAGES.items():
        module = modules.get(module_name)
        if module is None:
            versions[distribution] = NOT_IMPORTED
            continue
        version = getattr(module, "__version__", None)
        if not isinstance(version, str):
            version = installed_version(distribution)
        versions[distribution] = version
    return versions


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name: the first ``model name`` of ``cpuinfo``, else
    ``platform.processor()``, else ``platform.machine()``, else ``"unknown"``."""
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, sep, value = line.partition(":")
            if sep and key.strip() == "model name" and value.strip():
                return " ".join(value.split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def device_name(device: Any) -> str:
    """``cpu``, or ``cuda:N (card name)`` of a CUDA ``torch.device`` (or its string)."""
    text = str(device)
    if not text.startswith("cuda"):
        return text
    import torch

    dev = torch.device(text)
    index = dev.index if dev.index is not None else torch.cuda.current_device()
    try:
        name = torch.cuda.get_device_name(index)
    except (RuntimeError, AssertionError):
        return f"cuda:{index}"
    return f"cuda:{index} ({name})"


def collect_segment(start_step: int, device: Any, *, package_dir: Path,
                    modules: Mapping[str, ModuleType], cpuinfo: Path = Path("/proc/cpuinfo"),
                    git: str = "git", now: datetime.datetime | None = None) -> dict[str, Any]:
    """One segment's record (see the module's docstring)."""
    when = now or datetime.datetime.now(datetime.timezone.utc)
    return {
        "start_step": int(start_step),
        "started_at": when.astimezone(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        **code_version(package_dir, git=git),
        "python": platform.python_version(),
        "packages": package_versions(modules),
        "cpu": cpu_model(cpuinfo),
        "device": device_name(device),
    }


def read_segments(path: Path) -> list[dict[str, Any]] | None:
    """The segments of the provenance file of the run directory ``path``; ``None`` when it
    has none.

    Raises:
        ValueError: the file cannot be read or is not a provenance file (its message: why,
            without the path).
    """
    file = RunLayout(path).provenance
    try:
        text = file.read_text()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ValueError(exc.strerror or type(exc).__name__) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"not a provenance file of format {FORMAT}")
    segments = data.get("segments")
    if not isinstance(segments, list) or not all(isinstance(s, dict) for s in segments):
        raise ValueError(f"not a provenance file of format {FORMAT}")
    return segments


def record_segment(path: Path, start_step: int, device: Any) -> dict[str, Any]:
    """Adds this process's segment, starting at ``start_step`` on ``device``, to the provenance
    file of the run directory ``path`` (written atomically) and returns it. A file that
    cannot be read is replaced by one that starts with this segment.

    Raises:
        UserError: the file cannot be written (one line).
    """
    from pome_cli.runs.checkpoint import atomic_write_text

    package_dir = Path(__file__).resolve().parents[1]
    segment = collect_segment(start_step, device, package_dir=package_dir, modules=sys.modules)
    try:
        earlier = read_segments(path) or []
    except ValueError:
        earlier = []
    file = RunLayout(path).provenance
    text = json.dumps({"format": FORMAT, "segments": [*earlier, segment]}, indent=2) + "\n"
    try:
        atomic_write_text(file, text)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise UserError(f"cannot write {file}: {reason}") from None
    return segment
