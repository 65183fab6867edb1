"""The paper's tables (Tables 1 and 2 of Pan et al., AAAI 2019, shipped in
``pome_cli/paper_data``): which column a preset reproduces, and the paper's win counts."""

from __future__ import annotations

import csv
import io
from functools import cache
from importlib import resources

from pome_cli.runs.errors import UserError

PAPER_TABLES = {
    "table1": ("table1_ppo_vs_pome_decay.csv", "Table 1"),
    "table2": ("table2_ppo_modelbased_pome_nondecay.csv", "Table 2"),
}
PRESET_COLUMNS = {
    "atari-ppo": "ppo",
    "atari-decay": "pome_decay",
    "atari-nondecay": "pome_nondecay",
    "atari-model-based": "ppo_model_based",
}
"""Which paper column a preset reproduces."""
COLUMN_LABELS = {
    "ppo": "PPO",
    "pome_decay": "POME decay",
    "pome_nondecay": "POME non-decay",
    "ppo_model_based": "PPO model-based",
}
PAPER_CHOICES = ("auto", "table1", "table2", "none")


def check_paper_choice(choice: str) -> None:
    """:class:`UserError` unless ``choice`` is one of :data:`PAPER_CHOICES`."""
    if choice not in PAPER_CHOICES:
        raise UserError(f"--paper must be one of {', '.join(PAPER_CHOICES)}, got {choice!r}")


@cache
def paper_table(name: str) -> dict[str, dict[str, float]]:
    """``{game: {column: score}}`` of one of the paper's tables, as shipped."""
    filename, _ = PAPER_TABLES[name]
    text = resources.files("pome_cli").joinpath(f"paper_data/{filename}").read_text()
    return {
        row["game"]: {k: float(v) for k, v in row.items() if k != "game"}
        for row in csv.DictReader(io.StringIO(text))
    }


def paper_columns(choice: str, presets: list[str]) -> dict[str, str]:
    """``{column: table}`` to show: those of ``choice``, or (auto) those the presets match."""
    check_paper_choice(choice)
    if choice == "none":
        return {}
    tables = [choice] if choice != "auto" else list(PAPER_TABLES)
    wanted = {PRESET_COLUMNS[p] for p in presets if p in PRESET_COLUMNS}
    out: dict[str, str] = {}
    for table in tables:
        for column in next(iter(paper_table(table).values())):
            if column not in out and (choice != "auto" or column in wanted):
                out[column] = table
    return out


def paper_win_counts(columns: dict[str, str], envs: list[str]) -> list[str]:
    """The paper's win counts over all its games, and over the games of this sweep."""
    lines = []
    for column, table_name in columns.items():
        if column == "ppo":
            continue
        table = paper_table(table_name)
        label = f"{COLUMN_LABELS[column]} > PPO"
        wins = sum(row[column] > row["ppo"] for row in table.values())
        line = f"{label} on {wins} of {len(table)} ({PAPER_TABLES[table_name][1]})"
        ours = [e for e in envs if e in table]
        if ours and len(ours) < len(table):
            here = sum(table[e][column] > table[e]["ppo"] for e in ours)
            line += f"; on the {len(ours)} games of this sweep: {here} of {len(ours)}"
        lines.append(line)
    return lines
