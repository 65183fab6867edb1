"""Copy the finished runs of sweep directories into a committed result folder.

A finished run (its ``checkpoints/final.pt`` written) gives its ``config.yaml``,
``metrics.csv``, ``episodes.csv`` and, where it has one, ``provenance.json`` (the code and
machine it ran on) — never its checkpoints or TensorBoard files — to
``INTO/<preset>/<env>/seed<k>/``, which is what ``pome report`` reads from committed files.
A run already there with the same files is left alone (a ``provenance.json`` that only one of
the two has is not compared: runs made before runs recorded it have none); one that differs
is refused (one line, exit 2), since a result folder takes each (preset, env, seed) once.
With ``--keep-committed``, a rerun of a committed run (the same ``config.yaml``: a sweep on a
new machine starts again the runs of a variant that was only partly done) keeps the committed
copy, with a line saying so; one with another ``config.yaml`` is still refused. Prints one
line per run copied: its key, games and the mean raw score of its last 100 games.

    python docs/results/collect_finished_runs.py sweeps/minatar_study/minatar-ppo \\
        --into docs/results/minatar_study/runs
"""

from __future__ import annotations

import argparse
import csv
import filecmp
import shutil
import sys
import tempfile
from pathlib import Path

FILES = ("config.yaml", "metrics.csv", "episodes.csv")
"""What a committed run holds."""
OPTIONAL = ("provenance.json",)
"""What a committed run holds where the run wrote it (``pome_cli.runs.layout``)."""


def finished_runs(sweep_dir: Path) -> list[Path]:
    """The ``<preset>/<env>/seed<k>/`` run directories of a sweep whose final checkpoint exists."""
    return sorted(p.parents[1] for p in sweep_dir.glob("*/*/seed*/checkpoints/final.pt"))


def last_games_mean(episodes: Path, games: int = 100) -> tuple[int, float]:
    """The number of finished games and the mean score of the last ``games`` of them."""
    with episodes.open(newline="") as f:
        scores = [float(row["score"]) for row in csv.DictReader(f)]
    tail = scores[-games:]
    return len(scores), (sum(tail) / len(tail) if tail else float("nan"))


def collect(sweep_dir: Path, into: Path, keep_committed: bool = False) -> list[str]:
    """Copies every finished run of ``sweep_dir`` not yet in ``into``; returns the lines.

    ``keep_committed``: a finished run whose ``config.yaml`` equals the committed one's, but
    whose CSVs differ, keeps the committed copy (a line says so) instead of being refused.
    """
    lines = []
    for run in finished_runs(sweep_dir):
        key = run.relative_to(sweep_dir)
        dest = into / key
        missing = [name for name in FILES if not (run / name).exists()]
        if missing:
            raise SystemExit(f"error: {run} is finished but has no {', '.join(missing)}")
        if dest.exists():
            both = [n for n in OPTIONAL if (run / n).exists() and (dest / n).exists()]
            differ = [n for n in (*FILES, *both)
                      if not filecmp.cmp(run / n, dest / n, shallow=False)]
            if differ and keep_committed and "config.yaml" not in differ:
                lines.append(f"{key}: kept the committed copy ({', '.join(differ)} of this "
                             "rerun differ)")
            elif differ:
                raise SystemExit(f"error: {dest} already holds another run of {key} "
                                 f"({', '.join(differ)} differ); leave one of them out")
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        # Written beside and renamed: an interrupted copy leaves no half run behind.
        staging = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
        for name in (*FILES, *(n for n in OPTIONAL if (run / n).exists())):
            shutil.copy2(run / name, staging / name)
        staging.rename(dest)
        games, mean = last_games_mean(dest / "episodes.csv")
        lines.append(f"{key}: {games} games, last-100 mean {mean:.2f}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweeps", nargs="+", type=Path, help="sweep directories")
    parser.add_argument("--into", type=Path, required=True, help="the committed result folder")
    parser.add_argument("--keep-committed", action="store_true",
                        help="a rerun of a committed run (same config.yaml) keeps "
                             "the committed copy")
    args = parser.parse_args(argv)
    for sweep_dir in args.sweeps:
        if not sweep_dir.is_dir():
            print(f"error: {sweep_dir} is not a directory", file=sys.stderr)
            return 2
    try:
        for sweep_dir in args.sweeps:
            for line in collect(sweep_dir, args.into, args.keep_committed):
                print(line)
    except SystemExit as exc:
        print(exc, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
