"""How an attempt at a run ended, and whether it is worth another.

An attempt is one ``pome run`` process. Whether its run is finished follows one rule, the
same for the attempt's outcome, the next sweep's skip-or-resume and ``pome report``: the run
directory holds its final checkpoint (:meth:`~pome_cli.runs.layout.RunLayout.is_finished`).
So an attempt ends ``finished`` whenever it wrote ``final.pt``, whatever its process did
afterwards; one whose process then exited non-zero or died (a TensorBoard or W&B error at
shutdown, a signal just after the last checkpoint) finishes with a warning (:func:`settle`,
:func:`finished_warning`), its exit code and last error kept. Without ``final.pt`` an attempt
ends ``interrupted`` (SIGINT or SIGTERM: someone stopped it, and it wrote ``latest.pt``) or
``failed``. :func:`should_retry` says which failures the driver retries within the same
invocation: those where the process died or was lost, not those it would repeat word for
word.
"""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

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
    checkpoint (:meth:`RunLayout.is_finished`), and its output. A negative code is a signal
    that killed the process.

    With the final checkpoint the state is ``finished`` whatever the code; ``error`` is then
    ``None`` for exit 0, else what the process's end says (its last error line, or the
    signal), which :func:`finished_warning` turns into the attempt's warning.
    """
    if finished:
        return "finished", None if code == 0 else _exit_error(code, output)
    if code == 0:
        return "failed", f"the run exited 0 without writing {FINAL_CHECKPOINT}"
    if code in INTERRUPTED_CODES or -code in INTERRUPT_SIGNALS:
        return "interrupted", _exit_error(code, output)
    return "failed", _exit_error(code, output)


def _exit_error(code: int, output: str) -> str:
    """Why a process ended with ``code`` (not 0): the signal, or its last error line."""
    if code in INTERRUPTED_CODES or -code in INTERRUPT_SIGNALS:
        signum = code - 128 if code > 0 else -code
        return f"stopped by {signal.Signals(signum).name}"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return last_error_line(output) or f"exit code {code}"


def classify_ray_error(exc: BaseException) -> tuple[str, str]:
    """``(state, error)`` of an attempt whose Ray task raised ``exc`` instead of returning:
    ``interrupted`` when it was cancelled (the driver is stopping), else ``failed`` (its
    worker or node died, or the task itself raised)."""
    name = type(exc).__name__
    state = "interrupted" if "Cancel" in name else "failed"
    return state, f"{name}: {last_error_line(str(exc))}"


def finished_warning(returncode: int | None, error: str | None) -> str | None:
    """The warning of an attempt that wrote its final checkpoint, from how its process
    ended; ``None`` when it exited 0 and nothing went wrong.

    ``"finished (final.pt written) but its process exited 1: RuntimeError: ..."``; ``was
    killed by SIGKILL`` for a signal, ``its Ray task failed: ...`` without an exit code.
    """
    if returncode == 0 and not error:
        return None
    if returncode is None:
        how = f"its Ray task failed: {error}" if error else "its Ray task was lost"
    elif returncode < 0:
        how = f"its process was {error}" if error else f"its process died ({returncode})"
    elif returncode > 0:
        how = f"its process exited {returncode}" + (f": {error}" if error else "")
    else:
        how = f"its attempt reported: {error}"
    return f"finished ({FINAL_CHECKPOINT.name} written) but {how}"


def settle(outcome: dict[str, Any], finished: bool) -> dict[str, Any]:
    """``outcome`` (what an attempt's task returned, or what the driver made of its Ray
    error) under the one rule: ``finished`` (the run has its final checkpoint, as
    :meth:`RunLayout.is_finished` says to the next sweep and to ``pome report`` too) makes
    the state ``finished``, whatever the process did after writing it.

    The outcome's ``returncode`` and ``error`` are kept (they go to the attempt's
    ``history``); ``warning`` is :func:`finished_warning`'s, or ``None``.
    """
    if not finished:
        return {**outcome, "warning": None}
    warning = finished_warning(outcome.get("returncode"), outcome.get("error"))
    return {**outcome, "state": "finished", "warning": warning}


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
