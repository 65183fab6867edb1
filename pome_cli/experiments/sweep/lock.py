"""The lock of a sweep directory, ``.sweep.lock``: one ``pome sweep`` drives it at a time.

It is an ``flock`` on the file, so it is let go of when the driver exits, however it exits;
the file itself (with the holder's ``pid@host``) stays behind and means nothing alone.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from pome_cli.runs.errors import UserError

LOCK_FILE = ".sweep.lock"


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
