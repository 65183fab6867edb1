"""The CleanRL comparison's run files: a CleanRL run's games from its log, and a run's provenance.

``episodes LOG --into DIR``: the ``global_step=..., episodic_return=..., episodic_length=...``
lines that ``ppo_atari_gym1.py`` prints at the end of each game, as ``DIR/episodes.csv`` with
the columns ``pome`` writes for the same quantities (``global_step``, ``score``: the game's raw
points, ``frames``: its length in frames). ``provenance --into DIR --implementation NAME
--commit SHA --started-at ISO``: ``DIR/provenance.json`` in the format ``pome run`` writes
(:mod:`pome_cli.runs.provenance`: one segment, with the commit, the versions of python, torch,
gymnasium, ale-py, mujoco and minatar, the CPU model and the device) and the implementation's
name; run in the environment the runs ran in.

    python docs/results/cleanrl_atari/episodes.py episodes stdout.log --into run_dir
    python docs/results/cleanrl_atari/episodes.py provenance --into run_dir \
        --implementation cleanrl --commit fe8d8a03... --started-at 2026-12-25T13:06:00+00:00
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import re
from importlib import metadata
from pathlib import Path

from pome_cli.runs.provenance import cpu_model

GAME = re.compile(
    r"global_step=(\d+), episodic_return=([-\d.eE+]+), episodic_length=(\d+)")


def games(log: str) -> list[tuple[int, float, int]]:
    """Each game's (global step, raw score, length in frames), in the log's order."""
    return [(int(s), float(r), int(n)) for s, r, n in GAME.findall(log)]


def provenance(implementation: str, commit: str, started_at: str) -> dict[str, object]:
    packages = {}
    for name in ("torch", "gymnasium", "ale-py", "mujoco", "minatar"):
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = "not installed"
    segment = {"start_step": 0, "started_at": started_at, "implementation": implementation,
               "commit": commit, "dirty": False, "python": platform.python_version(),
               "packages": packages, "cpu": cpu_model(), "device": "cpu"}
    return {"format": 1, "segments": [segment]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    ep = sub.add_parser("episodes")
    ep.add_argument("log", type=Path)
    ep.add_argument("--into", type=Path, required=True)
    pv = sub.add_parser("provenance")
    pv.add_argument("--into", type=Path, required=True)
    pv.add_argument("--implementation", required=True)
    pv.add_argument("--commit", required=True)
    pv.add_argument("--started-at", required=True)
    args = parser.parse_args()
    if args.what == "episodes":
        rows = games(args.log.read_text())
        with (args.into / "episodes.csv").open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["global_step", "score", "frames"])
            writer.writerows(rows)
        print(f"{args.into}: {len(rows)} games")
    else:
        (args.into / "provenance.json").write_text(
            json.dumps(provenance(args.implementation, args.commit, args.started_at), indent=2)
            + "\n")


if __name__ == "__main__":
    main()
