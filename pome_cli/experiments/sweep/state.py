"""``sweep.json``: a sweep's plan and the state of each of its runs (:class:`SweepRecord`).

Each run's entry holds its state (``pending``, ``running``, ``finished``, ``failed``,
``interrupted``), its steps, SPS, last error, its ``warning`` (a finished run whose process
did not exit 0 after writing ``final.pt``; its exit code and error are in its history), the
number of attempts ever made and their ``history`` (one item per attempt: how it started,
how and why it ended). The file is written atomically after every change. Opening it
reconciles each entry with what the run's directory holds (a run is finished when it has
its final checkpoint: :meth:`RunLayout.is_finished`, the rule of the attempt's outcome and
of ``pome report`` too), so a driver that died, or a checkpoint deleted by hand, reads right.
Where the sweep keeps each run's log (``logs/<run key>.log``) is here too.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from pome_cli.experiments.sweep.outcome import finished_warning
from pome_cli.experiments.sweep.plan import Plan, RunSpec
from pome_cli.runs.errors import UserError
from pome_cli.runs.layout import RunLayout
from pome_cli.runs.run_state import run_progress

FORMAT = "pome-sweep-1"
"""The ``format`` tag of ``sweep.json``."""
SWEEP_FILE = "sweep.json"
LOG_DIR = "logs"
STATES = ("pending", "running", "finished", "failed", "interrupted")


def now() -> str:
    """The local time as ``sweep.json`` writes it."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def log_path(out: Path, key: str) -> Path:
    """Where the sweep in ``out`` keeps the output of every attempt of run ``key``."""
    return Path(out) / LOG_DIR / f"{key}.log"


def stop_request_path(out: Path, key: str) -> Path:
    """The file whose existence asks the attempt at run ``key`` to stop (beside its log)."""
    return Path(out) / LOG_DIR / f"{key}.stop"


def read_sweep_file(out: Path) -> dict[str, Any] | None:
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


class SweepRecord:
    """``sweep.json``: the plan and the state of each run, saved atomically."""

    read = staticmethod(read_sweep_file)

    def __init__(self, out: Path, plan: Plan, runs: dict[str, dict[str, Any]],
                 created: str) -> None:
        self.out = out
        self.plan = plan
        self.runs = runs
        self.created = created

    @property
    def path(self) -> Path:
        return self.out / SWEEP_FILE

    @classmethod
    def open(cls, out: Path, plan: Plan, specs: list[RunSpec]) -> SweepRecord:
        """The record of ``out`` for ``plan``, its states checked against the run dirs.

        :class:`UserError` if ``out`` holds another plan's sweep or is a run directory.
        """
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise UserError(f"--out {out} is not a directory")
        if RunLayout(out).is_run_dir():
            raise UserError(f"--out {out} is a run directory of 'pome run', not a sweep's")
        data = read_sweep_file(out)
        if data is not None:
            _check_same_plan(out, data, plan)
        old = data["runs"] if data is not None else {}
        runs = {spec.key: reconcile(out / spec.key, spec, old.get(spec.key)) for spec in specs}
        created = data.get("created", now()) if data is not None else now()
        return cls(out, plan, runs, created)

    def save(self) -> None:
        from pome_cli.runs.checkpoint import atomic_write_text

        payload = {
            "format": FORMAT,
            "plan": self.plan.to_dict(),
            "created": self.created,
            "updated": now(),
            "runs": self.runs,
        }
        atomic_write_text(self.path, json.dumps(payload, indent=2) + "\n")

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(STATES, 0)
        for run in self.runs.values():
            out[run["state"]] += 1
        return out

    def log(self, key: str) -> Path:
        """The log of run ``key``."""
        return log_path(self.out, key)

    def warnings(self) -> dict[str, str]:
        """``{run key: warning}`` of the finished runs that have one, in the plan's order."""
        return {key: run["warning"] for key, run in self.runs.items()
                if run["state"] == "finished" and run.get("warning")}


def _check_same_plan(out: Path, data: dict[str, Any], plan: Plan) -> None:
    """:class:`UserError` unless ``data`` (a ``sweep.json``) holds ``plan``."""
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


def reconcile(run_dir: Path, spec: RunSpec, old: dict[str, Any] | None) -> dict[str, Any]:
    """A run's entry of ``sweep.json``, made to agree with what its directory holds."""
    entry: dict[str, Any] = {
        "preset": spec.preset, "env": spec.env, "seed": spec.seed, "dir": spec.key,
        "state": "pending", "action": None, "attempts": 0, "steps": 0,
        "total_steps": spec.total_steps, "sps": None, "error": None,
        "started": None, "ended": None, "warning": None, "history": [],
    }
    if old:
        entry.update({k: v for k, v in old.items() if k in entry and k != "total_steps"})
    layout = RunLayout(run_dir)
    entry["steps"] = run_progress(run_dir)[0]
    if layout.is_finished():
        if entry["state"] != "finished" and not entry["warning"]:
            entry["warning"] = _last_attempt_warning(entry)
        entry["state"] = "finished"
        entry["error"] = None
        return entry
    entry["warning"] = None  # a finished run's, whose final checkpoint is gone
    if entry["state"] in ("running", "finished"):
        # A driver that died, or a final checkpoint deleted: the run continues from latest.pt.
        entry["state"] = "interrupted" if layout.is_run_dir() else "pending"
    elif entry["state"] == "interrupted" and not layout.is_run_dir():
        entry["state"] = "pending"
    return entry


def _last_attempt_warning(entry: dict[str, Any]) -> str | None:
    """The warning of a run found finished that its entry did not record so: that of its
    last attempt's exit, when that attempt is in the history (a sweep that recorded a run
    that exited non-zero after writing ``final.pt`` as failed); else ``None`` (the attempt
    that finished it never reported back: its driver died)."""
    history = entry.get("history") or []
    last = history[-1] if history else None
    if not isinstance(last, dict) or last.get("attempt") != entry.get("attempts"):
        return None
    return finished_warning(last.get("returncode"), last.get("error"))


def record_attempt(entry: dict[str, Any], outcome: dict[str, Any]) -> None:
    """Appends the attempt that just ended to the entry's ``history``.

    ``outcome`` is what the worker returned (or what the driver made of a Ray error); the
    attempt's number is the entry's ``attempts``, counted over every invocation.
    """
    entry.setdefault("history", []).append({
        "attempt": int(entry.get("attempts") or 0),
        "action": outcome.get("action") or entry.get("action"),
        "started": entry.get("started"),
        "ended": now(),
        "state": outcome["state"],
        "returncode": outcome.get("returncode"),
        "error": outcome.get("error"),
        "steps": outcome.get("steps"),
        "host": outcome.get("host"),
    })
