"""Checkpoints: written atomically, validated when read.

A checkpoint is a ``torch.save`` dict with ``format`` = :data:`FORMAT` that holds only
tensors and plain data (numbers, strings, lists, dicts; generator states as byte tensors).
Reading uses ``torch.load(..., weights_only=True)``: a file that holds any other object, such
as one that would run code when unpickled, is refused before anything in it runs.

Writing goes to a temporary file in the same directory, which is flushed, fsynced and renamed
over the target, so a crash never leaves a half-written ``latest.pt``; temporary files that a
killed writer left behind are hidden (``.latest.pt.*.tmp``) and never read. The file gets the
mode that the user's umask gives any new file (``0o666 & ~umask``, e.g. 0644), not the 0600 of
the temporary file, so that the host user can read what a root container wrote.

A file that cannot be loaded gets one line that says what it is: missing, empty or truncated
at N bytes, not a PyTorch checkpoint file, a PyTorch file that is not a pome checkpoint, or
one that holds pickled objects (refused). PyTorch's own, many-line messages are never shown.
"""

from __future__ import annotations

import os
import pickle
import re
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import torch

from pome_cli.runs.errors import UserError

FORMAT = "pome-checkpoint-1"
"""The format tag; a checkpoint with another one is refused."""

REQUIRED = ("format", "config", "agent", "optimizer", "wrapper", "global_step", "iteration")

_ZIP_MAGIC = b"PK\x03\x04"
"""How a ``torch.save`` file (a zip archive) starts."""
_PICKLE_PROTO = b"\x80"
"""How a legacy (pre-1.6, not zip) ``torch.save`` file starts: a pickle protocol opcode."""


def current_umask() -> int:
    """The process's umask, read without changing it where Linux allows (``/proc``)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore it (not thread-safe, but brief)
    os.umask(mask)
    return mask


def new_file_mode() -> int:
    """The mode ``open(path, "w")`` would give a new file: ``0o666`` less the umask."""
    return 0o666 & ~current_umask()


def atomic_write_bytes(path: Path, write: Any) -> None:
    """Calls ``write(file)`` on a temporary file beside ``path``, then renames it over ``path``.

    The file ends with the mode of any new file (:func:`new_file_mode`), not ``mkstemp``'s 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            os.chmod(tmp, new_file_mode())
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def remove_stale_temporaries(directory: Path) -> list[Path]:
    """Deletes the temporary files that a killed writer left in ``directory``; returns them."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = sorted(directory.glob(".*.tmp"))
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def atomic_write_text(path: Path, text: str) -> None:
    """Writes ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Saves ``state`` (plus the format tag) to ``path`` atomically."""
    payload = {"format": FORMAT, **state}
    atomic_write_bytes(path, lambda f: torch.save(payload, f))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Loads and checks a checkpoint; :class:`UserError` (one line) if it is missing, damaged
    or not a pome checkpoint."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"checkpoint not found: {path}")
    if not path.is_file():
        raise UserError(f"checkpoint is not a file: {path}")
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(len(_ZIP_MAGIC))
    except OSError as exc:
        raise UserError(f"cannot read checkpoint {path}: {exc.strerror or exc}") from None
    if size == 0 or (len(head) < len(_ZIP_MAGIC) and _ZIP_MAGIC.startswith(head)):
        raise _truncated(path, size)
    if head == _ZIP_MAGIC:
        _check_archive(path, size)
    elif not head.startswith(_PICKLE_PROTO):
        raise UserError(
            f"checkpoint {path} is not a pome checkpoint (not a PyTorch checkpoint file)"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise _load_error(path, size, head, exc) from None
    _check_contents(path, state)
    return state


def _truncated(path: Path, size: int) -> UserError:
    return UserError(
        f"checkpoint {path} is truncated at {size:,} bytes "
        "(the file is incomplete; was it copied while being written?)"
    )


def _check_archive(path: Path, size: int) -> None:
    """A zip file: truncated if its end record is missing; foreign if it holds no pickle."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except zipfile.BadZipFile as exc:
        if "not a zip file" in str(exc).lower():  # no end-of-archive record: the end is missing
            raise _truncated(path, size) from None
        raise UserError(
            f"checkpoint {path} is corrupt (its zip directory is damaged: {_sentence(exc)})"
        ) from None
    except Exception:  # a damaged directory can fail in odd ways (bad names, offsets)
        raise UserError(f"checkpoint {path} is corrupt (its zip directory is damaged)") from None
    if not any(name.endswith("/data.pkl") or name == "data.pkl" for name in names):
        raise UserError(
            f"checkpoint {path} is not a pome checkpoint (a zip archive, but not a PyTorch "
            "checkpoint file: it holds no data.pkl)"
        )


def _load_error(path: Path, size: int, head: bytes, exc: Exception) -> UserError:
    """The one line for a file that ``torch.load`` failed on."""
    text = str(exc)
    refused = re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if isinstance(exc, pickle.UnpicklingError) and refused:
        return UserError(
            f"refusing to load {path}: it holds a pickled object ({refused.group(1)}), not only "
            "tensors and plain data (unpickling it could run code); pome checkpoints never do"
        )
    if isinstance(exc, EOFError) or "Ran out of input" in text:
        return _truncated(path, size)
    if head == _ZIP_MAGIC:
        bad = _bad_member(path)
        if bad is not None:
            return UserError(f"checkpoint {path} is corrupt ({bad} fails its CRC check)")
    return UserError(f"checkpoint {path} is corrupt (PyTorch cannot read it: {_sentence(exc)})")


def _bad_member(path: Path) -> str | None:
    """The first member of the zip archive whose data does not match its CRC, if any."""
    try:
        with zipfile.ZipFile(path) as archive:
            return archive.testzip()
    except Exception:
        return None


def _sentence(exc: BaseException) -> str:
    """A library message's first sentence, whole (never cut), else the exception's type."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip()
    text = re.sub(r"^\[enforce fail at [^\]]*\]\s*\.?\s*", "", text)
    first = re.split(r"(?<=[.!?])\s|\n", text, maxsplit=1)[0].strip().rstrip(".")
    if not first or len(first) > 120:
        return type(exc).__name__
    return first


def _check_contents(path: Path, state: Any) -> None:
    """A loaded file: a dict with pome's format tag and every entry a checkpoint needs."""
    if not isinstance(state, dict):
        raise UserError(
            f"checkpoint {path} is not a pome checkpoint (no dict of pome's entries: "
            f"the PyTorch file holds a {type(state).__name__})"
        )
    if "format" not in state:
        keys = ", ".join(str(k) for k in list(state)[:5]) + (", …" if len(state) > 5 else "")
        raise UserError(
            f"checkpoint {path} is not a pome checkpoint (no 'format' entry; the PyTorch file "
            f"holds {('the keys ' + keys) if state else 'an empty dict'})"
        )
    if state["format"] != FORMAT:
        tag = state["format"]
        shown = repr(tag) if isinstance(tag, str) and len(tag) <= 40 else type(tag).__name__
        raise UserError(
            f"checkpoint {path} is not a pome checkpoint (format {shown}, expected '{FORMAT}')"
        )
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise UserError(f"checkpoint {path} is incomplete: missing {', '.join(missing)}")
