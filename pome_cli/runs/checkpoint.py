"""Checkpoints: written atomically, validated when read.

A checkpoint is a ``torch.save`` dict with ``format`` = :data:`FORMAT` that holds only
tensors and plain data (numbers, strings, lists, dicts; generator states as byte tensors).
Reading uses ``torch.load(..., weights_only=True)``: a file that holds any other object, such
as one that would run code when unpickled, is refused before anything in it runs.

Writing goes to a temporary file in the same directory, which is flushed, fsynced and renamed
over the target, so a crash never leaves a half-written ``latest.pt``; temporary files that a
killed writer left behind are hidden (``.latest.pt.*.tmp``) and never read.
"""

from __future__ import annotations

import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

import torch

from pome_cli.runs.errors import UserError

FORMAT = "pome-checkpoint-1"
"""The format tag; a checkpoint with another one is refused."""

REQUIRED = ("format", "config", "agent", "optimizer", "wrapper", "global_step", "iteration")


def atomic_write_bytes(path: Path, write: Any) -> None:
    """Calls ``write(file)`` on a temporary file beside ``path``, then renames it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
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
    """Loads and checks a checkpoint; :class:`UserError` if it is missing, corrupt or foreign."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"checkpoint not found: {path}")
    if not path.is_file():
        raise UserError(f"checkpoint is not a file: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        unsafe = isinstance(exc, pickle.UnpicklingError) and (
            "weights only" in str(exc).lower() or "weights_only" in str(exc)
        )
        if unsafe:
            raise UserError(
                f"refusing to load {path}: it holds objects other than tensors and plain data "
                "(unpickling them could run code); pome checkpoints never do"
            ) from None
        reason = " ".join(str(exc).split())[:160]
        raise UserError(f"checkpoint {path} is corrupt or truncated ({reason})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise UserError(f"{path} is not a pome checkpoint (expected format '{FORMAT}')")
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise UserError(f"checkpoint {path} is incomplete: missing {', '.join(missing)}")
    return state
