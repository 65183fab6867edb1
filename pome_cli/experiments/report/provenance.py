"""Where a report's runs came from: per preset, the commits, versions, CPUs and devices in
its runs' ``provenance.json`` (:mod:`pome_cli.runs.provenance`), and a warning for each preset
whose runs mix them.

Every run with a directory counts (finished or not); a resumed run brings each of its
segments. A run without the file (one made before runs recorded it, such as the committed
older studies) is *not recorded*, never an error; a file that cannot be read is counted as
not recorded, with a warning.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pome_cli.experiments.report.reading import RunData
from pome_cli.runs.layout import PROVENANCE_FILE
from pome_cli.runs.provenance import PACKAGES, read_segments

NOT_RECORDED = "not recorded"
COMMIT_DIGITS = 12
"""The digits of a commit the report shows."""


def _commit(segment: dict[str, Any]) -> str:
    commit = segment.get("commit")
    if isinstance(commit, str) and commit:
        return commit[:COMMIT_DIGITS]
    return "no checkout"


def _dirty(segment: dict[str, Any]) -> str:
    dirty = segment.get("dirty")
    return "yes" if dirty is True else "no" if dirty is False else "—"


def _key(name: str) -> Callable[[dict[str, Any]], str]:
    return lambda segment: str(segment.get(name, NOT_RECORDED))


def _package(name: str) -> Callable[[dict[str, Any]], str]:
    def value(segment: dict[str, Any]) -> str:
        packages = segment.get("packages")
        return str(packages.get(name, NOT_RECORDED)) if isinstance(packages, dict) else (
            NOT_RECORDED
        )

    return value


FIELDS: dict[str, Callable[[dict[str, Any]], str]] = {
    "commit": _commit,
    "dirty": _dirty,
    "pome-rl": _key("pome_rl"),
    "python": _key("python"),
    **{name: _package(name) for name in PACKAGES},
    "CPU": _key("cpu"),
    "device": _key("device"),
}
"""The report's columns: name → a segment's value."""


@dataclass
class PresetProvenance:
    """What the runs of one preset recorded."""

    preset: str
    runs: int = 0
    """Runs with a directory."""
    recorded: int = 0
    """Of them, runs with a readable provenance file."""
    values: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per field of :data:`FIELDS`, each value seen and the number of runs it was seen in."""
    unreadable: list[tuple[str, str]] = field(default_factory=list)
    """``(run key, why)`` of each provenance file that could not be read."""

    @property
    def mixed(self) -> dict[str, list[str]]:
        """The fields whose recorded runs hold more than one value, with their values."""
        return {name: list(seen) for name, seen in self.values.items() if len(seen) > 1}


def preset_provenance(runs: Sequence[RunData], order: Sequence[str]) -> list[PresetProvenance]:
    """One :class:`PresetProvenance` per preset of ``order`` (the report's order)."""
    found = {preset: PresetProvenance(preset) for preset in order}
    for run in runs:
        if run.status == "missing" or run.preset not in found:
            continue
        summary = found[run.preset]
        summary.runs += 1
        try:
            segments = read_segments(Path(run.path))
        except ValueError as exc:
            summary.unreadable.append((run.key, str(exc)))
            continue
        if not segments:
            continue
        summary.recorded += 1
        for name, value_of in FIELDS.items():
            seen = summary.values.setdefault(name, {})
            for value in dict.fromkeys(value_of(s) for s in segments):
                seen[value] = seen.get(value, 0) + 1
    return list(found.values())


def _counted(seen: dict[str, int]) -> str:
    return ", ".join(f"{value} in {n} run{'s' if n != 1 else ''}" for value, n in seen.items())


def mix_warnings(provenance: Sequence[PresetProvenance]) -> list[str]:
    """One line per preset whose recorded runs mix commits, versions, CPUs or devices, and
    one per provenance file that cannot be read."""
    lines = []
    for summary in provenance:
        mixed = summary.mixed
        if mixed:
            parts = ", ".join(f"{name} ({_counted(summary.values[name])})" for name in mixed)
            lines.append(f"the runs of {summary.preset} differ in {parts}")
        lines += [f"{key}: {PROVENANCE_FILE} cannot be read ({why}); counted as "
                  f"{NOT_RECORDED}" for key, why in summary.unreadable]
    return lines


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def provenance_section(provenance: Sequence[PresetProvenance]) -> list[str]:
    """The lines of ``report.md``'s "Provenance" section: the table, then the warnings."""
    lines = ["", "## Provenance", "",
             f"The code and machine each preset's runs came from, read from their "
             f"`{PROVENANCE_FILE}` (a resumed run brings each of its starts): the commit "
             f"(first {COMMIT_DIGITS} digits; *dirty*: a tracked file differed from it; *no "
             "checkout*: pome-rl ran from an installed package), the versions of the packages "
             f"the run had imported, the CPU and the device. *{NOT_RECORDED}*: runs without "
             "the file (made by a version of pome that did not write it).", ""]
    header = ["preset", "recorded", *FIELDS]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for summary in provenance:
        cells = [summary.preset, f"{summary.recorded} of {summary.runs}"]
        for name in FIELDS:
            seen = summary.values.get(name)
            cells.append(", ".join(seen) if seen else NOT_RECORDED)
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    warnings = mix_warnings(provenance)
    lines.append("")
    if warnings:
        lines += [f"- **warning**: {line}" for line in warnings]
    else:
        lines.append("No preset's recorded runs mix commits, versions, CPUs or devices.")
    return lines
