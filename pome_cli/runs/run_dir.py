"""Run directories: created atomically, recognised and checked when resumed, and the one
line for one that cannot be made or written (a file in the way, a kernel file system such as
``/proc``, a read-only directory, a full disk).

What a run directory holds, and under which names, is :mod:`pome_cli.runs.layout`. A new one
is first built under a temporary name beside its target and renamed into place once its
config file is written, so a directory with the run's name is always a complete run
directory. It gets the mode the user's umask gives a new directory (``0o777 & ~umask``, e.g.
0755), not the 0700 of the temporary one; the files in it are made as any new file is
(``0o666 & ~umask``).
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
import time
from pathlib import Path

from pome_cli.runs import config as config_mod
from pome_cli.runs.config import Config
from pome_cli.runs.errors import UserError
from pome_cli.runs.layout import CHECKPOINTS_DIR, CONFIG_FILE, RunLayout

CHECKPOINTS = CHECKPOINTS_DIR
"""The checkpoints folder's name (kept for the callers written before :mod:`layout`)."""


def default_run_dir(cfg: Config, preset: str, display: str, root: Path = Path("runs")) -> Path:
    """``runs/<env>__<preset>__seed<k>__<time>`` (a config file's stem for ``<preset>``)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return root / f"{display}__{config_mod.source_label(preset)}__seed{cfg.seed}__{stamp}"


def create_run_dir(path: Path, cfg: Config) -> Path:
    """Creates ``path`` with its config file atomically; refuses an existing non-empty one,
    and one that cannot be made (a read-only or immutable parent, a file in the way) with one
    line naming the directory and the problem."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"--run-dir {path} is a file, not a directory; choose another --run-dir")
    if path.exists() and any(path.iterdir()):
        hint = " use --resume to continue it," if is_run_dir(path) else ""
        raise UserError(f"run directory {path} already exists;{hint} or choose another --run-dir")
    if path.parent.exists() and not path.parent.is_dir():
        raise UserError(f"cannot create run directory {path}: {path.parent} is not a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create run directory {path}: {_reason(exc)}") from None
    try:
        tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    except OSError as exc:
        raise UserError(
            f"cannot create run directory {path}: {_cannot_create_in(path.parent, exc)}"
        ) from None
    try:
        os.chmod(tmp, new_dir_mode())  # mkdtemp's is 0700, whatever the umask
        staged = RunLayout(tmp)
        staged.checkpoints.mkdir()
        # The derived sizes as a comment: the steps that will run, not only the budget asked.
        staged.config.write_text(run_config_text(cfg))
        if path.exists():
            path.rmdir()
        os.replace(tmp, path)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise UserError(f"cannot create run directory {path}: {_reason(exc)}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def run_config_text(cfg: Config) -> str:
    """What a run directory's ``config.yaml`` holds: the resolved config, then the derived
    sizes as a comment (the steps that will run, not only the budget asked)."""
    return config_mod.to_yaml(cfg) + config_mod.derived_line(cfg)


def write_run_config(path: Path, cfg: Config) -> None:
    """Writes the run directory ``path``'s ``config.yaml`` for ``cfg``, atomically."""
    from pome_cli.runs.checkpoint import atomic_write_text

    config = RunLayout(path).config
    try:
        atomic_write_text(config, run_config_text(cfg))
    except OSError as exc:
        raise UserError(f"cannot write {config}: {_reason(exc)}") from None


KERNEL_FILE_SYSTEMS = frozenset({
    "proc", "sysfs", "cgroup", "cgroup2", "debugfs", "tracefs", "securityfs", "pstore",
    "bpf", "configfs", "fusectl", "mqueue", "efivarfs", "binfmt_misc", "autofs", "nsfs",
})
"""File systems that the kernel fills itself (``/proc``, ``/sys``, …): none holds files of
anyone's making, whatever its permissions say."""


def file_system_type(path: Path) -> str | None:
    """The type of the file system ``path`` is on (``ext4``, ``proc``, ``tmpfs``), read from
    ``/proc/self/mountinfo``; ``None`` where that cannot be read (not Linux)."""
    try:
        lines = Path("/proc/self/mountinfo").read_text().splitlines()
    except OSError:
        return None
    target = os.path.realpath(path)
    best, kind = "", None
    for line in lines:
        fields, _, rest = line.partition(" - ")
        parts = fields.split()
        if len(parts) < 5 or not rest:
            continue
        point = parts[4].replace("\\040", " ")
        inside = target == point or target.startswith(point.rstrip("/") + "/")
        if inside and len(point) >= len(best):
            best, kind = point, rest.split()[0]
    return kind


def _cannot_create_in(parent: Path, exc: OSError) -> str:
    """Why nothing can be created in the existing directory ``parent`` (``exc``: the error
    creating something there), as a phrase naming the real cause."""
    kind = file_system_type(parent)
    if kind in KERNEL_FILE_SYSTEMS:
        return (f"{parent} is on the kernel's {kind} file system, which holds no files of "
                "ours; choose a --run-dir on a disk")
    reason = exc.strerror or type(exc).__name__
    if exc.errno == errno.EROFS:
        return f"{parent} is on a read-only file system"
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"no space left where {parent} is ({reason})"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"its parent {parent} is not writable ({reason})"
    return f"nothing can be created in its parent {parent} ({reason})"


def _reason(exc: OSError) -> str:
    """An OS error as a short phrase, with the path it names when that is another one
    (``Permission denied: 'runs'``)."""
    reason = exc.strerror or type(exc).__name__
    return f"{reason}: '{exc.filename}'" if exc.filename else reason


WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS})
"""The errors that mean a file could not be written, wherever they come from."""
_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def is_write_error(path: Path, exc: OSError) -> bool:
    """Whether ``exc`` is the run directory ``path`` failing to be written: an error of
    :data:`WRITE_ERRNOS`, or a refused or failed write (``EACCES``, ``EPERM``, ``EIO``) of a
    file in it."""
    if exc.errno in WRITE_ERRNOS:
        return True
    if exc.errno not in (errno.EACCES, errno.EPERM, errno.EIO) or not exc.filename:
        return False
    root = os.path.realpath(path)
    return os.path.realpath(os.fsdecode(exc.filename)).startswith(root + os.sep)


def write_failure(path: Path, exc: OSError, *, step: int) -> UserError:
    """The one line for a run that stopped at ``step`` because its run directory ``path``
    could not be written (``exc``): the cause, and how to go on once it is fixed. The writes
    are atomic, so the checkpoint is the last whole one and no partial file is left."""
    fix = "free some space" if exc.errno in _SPACE_ERRNOS else "make it writable"
    if RunLayout(path).latest.is_file():
        then = f"{fix}, then continue from its last checkpoint: pome run --resume {path}"
    else:
        then = (f"no checkpoint was saved yet: {fix}, then start it again from the beginning: "
                f"pome run --resume {path}")
    return UserError(
        f"cannot write to run directory {path} (stopped at step {step:,}): {_reason(exc)}; "
        f"{then}"
    )


def new_dir_mode() -> int:
    """The mode ``mkdir`` would give a new directory: ``0o777`` less the umask."""
    from pome_cli.runs.checkpoint import current_umask

    return 0o777 & ~current_umask()


def is_run_dir(path: Path) -> bool:
    """Whether ``path`` looks like a run directory (has its config file)."""
    return RunLayout(path).is_run_dir()


def checkpoint_path(path: Path, which: str) -> Path:
    """The checkpoint ``which`` (``"latest"``, ``"final"``) of the run directory ``path``."""
    return RunLayout(path).checkpoint(which)


def require_run_dir(path: Path) -> Path:
    """``path`` if it is a run directory, else :class:`UserError`."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"--resume: {path} does not exist")
    if not path.is_dir():
        raise UserError(f"--resume: {path} is a file, not a run directory")
    if not is_run_dir(path):
        raise UserError(f"--resume: {path} is not a run directory (no {CONFIG_FILE})")
    return path


def require_checkpoints_dir(path: Path) -> None:
    """Refuses (:class:`UserError`) to resume the run directory ``path`` when its
    ``checkpoints/`` folder is gone: there is nothing to continue from, and starting again in
    place would overwrite what the run logged. The line says how to start over on purpose."""
    layout = RunLayout(path)
    if layout.checkpoints.is_dir():
        return
    what = "is a file" if layout.checkpoints.exists() else "is missing"
    raise UserError(
        f"--resume: {layout.checkpoints} {what}, so {path} has no checkpoint to continue from; "
        f"to start the run over on purpose, in a new directory: pome run --config "
        f"{layout.config} --run-dir NEW_DIR"
    )


def require_writable(path: Path) -> None:
    """Refuses (:class:`UserError`, one line) to resume the run directory ``path`` when a
    resume could not write it: new files in it, ``checkpoints/`` or ``tensorboard/``, or the
    existing ``config.yaml``, ``metrics.csv`` and ``episodes.csv`` that it rewrites.

    It writes nothing to find out: :func:`os.access` asks the kernel, which answers for
    permissions, immutable files and directories (``chattr +i``, which binds root too) and
    read-only file systems alike.
    """
    layout = RunLayout(path)
    folders = [layout.root, layout.checkpoints, layout.tensorboard]
    files = [layout.config, layout.metrics, layout.episodes]
    for where in [p for p in folders if p.is_dir()] + [p for p in files if p.exists()]:
        if not os.access(where, os.W_OK | (os.X_OK if where.is_dir() else 0)):
            why = "on a read-only file system" if _on_read_only_mount(where) else "not writable"
            raise UserError(
                f"cannot resume {path}: {where} is {why}, and a resume writes to its run "
                "directory; make it writable, or copy the run directory elsewhere and resume "
                "the copy"
            )


def _on_read_only_mount(path: Path) -> bool:
    """Whether ``path`` is on a file system mounted read-only."""
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):
        return False


def load_run_config(path: Path) -> Config:
    """The config a run directory was started with."""
    from omegaconf import OmegaConf

    config = RunLayout(path).config
    try:
        data = OmegaConf.to_container(OmegaConf.load(config))
    except Exception as exc:
        raise UserError(f"cannot read {config}: {exc}") from None
    return config_mod.from_dict(data)  # type: ignore[arg-type]
