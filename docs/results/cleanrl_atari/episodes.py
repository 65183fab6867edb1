"""The CleanRL comparison's run files: a CleanRL run's games from its log, and a run's provenance.

``episodes LOG --into DIR``: the ``global_step=..., episodic_return=..., episodic_length=...``
lines that ``ppo_atari_gym1.py`` prints at the end of each game, as ``DIR/episodes.csv`` with
the columns ``pome`` writes for the same quantities (``global_step``, ``score``: the game's raw
points, ``frames``: its length in frames). ``provenance --into DIR --code TEXT``:
``DIR/provenance.json`` with the code (``TEXT``: the implementation and its commit), the
versions of python, torch, gymnasium, ale-py and numpy, and the CPU model.

    python docs/results/cleanrl_atari/episodes.py episodes stdout.log --into run_dir
    python docs/results/cleanrl_atari/episodes.py provenance --into run_dir --code "cleanrl fe8d8a0"
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import re
from importlib import metadata
from pathlib import Path

GAME = re.compile(
    r"global_step=(\d+), episodic_return=([-\d.eE+]+), episodic_length=(\d+)")


def games(log: str) -> list[tuple[int, float, int]]:
    """Each game's (global step, raw score, length in frames), in the log's order."""
    return [(int(s), float(r), int(n)) for s, r, n in GAME.findall(log)]


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def provenance(code: str) -> dict[str, object]:
    versions = {}
    for name in ("torch", "gymnasium", "ale-py", "numpy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"code": code, "python": platform.python_version(), "versions": versions,
            "cpu": cpu_model(), "device": "cpu"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    ep = sub.add_parser("episodes")
    ep.add_argument("log", type=Path)
    ep.add_argument("--into", type=Path, required=True)
    pv = sub.add_parser("provenance")
    pv.add_argument("--into", type=Path, required=True)
    pv.add_argument("--code", required=True)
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
            json.dumps(provenance(args.code), indent=2) + "\n")


if __name__ == "__main__":
    main()
