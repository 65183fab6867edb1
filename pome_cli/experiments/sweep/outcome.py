"""How an attempt at a run ended, and whether it is worth another.

An attempt is one ``pome run`` process. It ends ``finished`` (exit 0 with the final
checkpoint), ``interrupted`` (SIGINT or SIGTERM: someone stopped it, and it wrote
``latest.pt``) or ``failed``. :func:`should_retry` says which failures the driver retries
within the same invocation: those where the process died or was lost, not those it would
repeat word for word.
"""

from __future__ import annotations

import signal
from pathlib import Path

from pome_cli.runs.layout import RunLayout

INTERRUPT_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals that mean someone stopped the run; ``pome run`` exits ``128 + signal``."""
INTERRUPTED_CODES = tuple(128 + int(s) for s in INTERRUPT_SIGNALS)
USER_ERROR_CODE = 2
"""``pome run``'s exit code for bad input (one ``error: ...`` line): the same every time."""
FINAL_CHECKPOINT = RunLayout(Path()).final
"""The final checkpoint's path inside a run directory."""


def last_error_line(text: str) -> str:
    """The line of a run's output that says why it failed (its last non-empty line)."""
    for line in reversed(text.splitlines()):
        if line.strip():
            return line.strip()
    return ""


def classify_exit(code: int, finished: bool, output: str) -> tuple[str, str | None]:
    """``(state, error)`` of an attempt from its exit code, whether it wrote its final
    checkpoint, and its output. A negative code is a signal that killed the process."""
    if code == 0 and finished:
        return "finished", None
    if code == 0:
        return "failed", f"the run exited 0 without writing {FINAL_CHECKPOINT}"
    if code in INTERRUPTED_CODES or -code in INTERRUPT_SIGNALS:
        signum = code - 128 if code > 0 else -code
        return "interrupted", f"stopped by {signal.Signals(signum).name}"
    if code < 0:
        return "failed", f"killed by {signal.Signals(-code).name}"
    return "failed", last_error_line(output) or f"exit code {code}"


def classify_ray_error(exc: BaseException) -> tuple[str, str]:
    """``(state, error)`` of an attempt whose Ray task raised ``exc`` instead of returning:
    ``interrupted`` when it was cancelled (the driver is stopping), else ``failed`` (its
    worker or node died, or the task itself raised)."""
    name = type(exc).__name__
    state = "interrupted" if "Cancel" in name else "failed"
    return state, f"{name}: {last_error_line(str(exc))}"


def should_retry(state: str, returncode: int | None) -> bool:
    """Whether an attempt that ended so gets another one in the same invocation.

    Retried: a ``failed`` attempt whose process was killed by a signal other than SIGINT or
    SIGTERM (SIGKILL, the OOM killer's, SIGSEGV...), whose Ray worker or node was lost (no
    exit code: ``returncode`` is ``None``), or that exited non-zero other than with a user
    error. Not retried: a finished or interrupted attempt, a user error (exit 2: a bad
    config, a checkpoint that does not fit it), or an exit 0 without the final checkpoint;
    each would end the same way again.
    """
    return state == "failed" and returncode not in (0, USER_ERROR_CODE)
