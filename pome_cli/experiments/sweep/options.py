"""How to run a sweep's plan (:class:`SweepOptions`): where, with what resources, how many
runs at a time, how often to retry a run that dies. Unlike the plan, these may change
between two invocations on the same directory.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pome_cli.experiments.sweep.ray_backend import parse_address
from pome_cli.runs.errors import UserError

DEFAULT_MAX_RETRIES = 2


@dataclass
class SweepOptions:
    """How to run the plan (not part of it: these may change between invocations)."""

    out: Path
    address: str | None = None
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    max_concurrent: int | None = None
    sps: float | None = None
    """Per-run SPS for the dry run's estimate (default: measured from finished runs)."""
    max_retries: int = DEFAULT_MAX_RETRIES
    """Attempts after the first for a run whose process dies, within one invocation."""


def check_options(opts: SweepOptions) -> None:
    """:class:`UserError` for an option out of range."""
    if opts.cpus_per_run <= 0:
        raise UserError(f"--cpus-per-run must be > 0, got {opts.cpus_per_run:g}")
    if opts.gpus_per_run < 0:
        raise UserError(f"--gpus-per-run must be >= 0, got {opts.gpus_per_run:g}")
    if opts.max_concurrent is not None and opts.max_concurrent < 1:
        raise UserError(f"--max-concurrent must be >= 1, got {opts.max_concurrent}")
    if opts.sps is not None and opts.sps <= 0:
        raise UserError(f"--sps must be > 0, got {opts.sps:g}")
    if opts.max_retries < 0:
        raise UserError(f"--max-retries must be >= 0, got {opts.max_retries}")
    if opts.address is not None:
        parse_address(opts.address)
