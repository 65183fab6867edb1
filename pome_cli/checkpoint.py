"""Checkpoints: written atomically, validated when read.

A checkpoint is a ``torch.save`` dict with ``format`` = :data:`FORMAT`. Writing goes to a
temporary file in the same directory, which is flushed, fsynced and renamed over the target,
so a crash never leaves a half-written ``latest.pt``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from pome_cli.errors import UserError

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
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a damaged file
        reason = " ".join(str(exc).split())[:160]
        raise UserError(f"checkpoint {path} is corrupt or truncated ({reason})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise UserError(f"{path} is not a pome checkpoint (expected format '{FORMAT}')")
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise UserError(f"checkpoint {path} is incomplete: missing {', '.join(missing)}")
    return state
