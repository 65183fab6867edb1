"""What a run directory says about its run, read while it trains or after: the last row of a
CSV file, and the run's progress (steps and SPS of its last logged iteration).

Only the head and tail of a file are read, so polling a long run costs the same as a short
one, and a row that the run is still writing is skipped. Where the files are is
:mod:`pome_cli.runs.layout`'s business; whether a run finished is
:meth:`~pome_cli.runs.layout.RunLayout.is_finished`.
"""

from __future__ import annotations

import os
from pathlib import Path

from pome_cli.runs.layout import RunLayout

STEP_COLUMN = "global_step"
SPS_COLUMN = "charts/SPS"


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
    row = read_last_row(RunLayout(run_dir).metrics)
    if row is None:
        return 0, float("nan")
    try:
        return int(float(row[STEP_COLUMN])), float(row.get(SPS_COLUMN, "nan"))
    except (KeyError, ValueError):
        return 0, float("nan")
