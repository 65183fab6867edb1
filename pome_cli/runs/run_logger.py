"""What a run writes while it trains: metrics.csv, episodes.csv, TensorBoard, W&B.

* ``metrics.csv``: one row per iteration, the columns of
  :class:`~pome_cli.runs.metrics.IterationMetrics` (first ``global_step``, names as in CleanRL).
* ``episodes.csv``: ``global_step,score,length``, one row per finished game (raw score); a
  run of an env that reports success (MiniGrid) adds ``success`` (1 or 0).
* ``tensorboard/``: the same metrics as TensorBoard scalars.
* W&B (``--track``): offline when there are no credentials; it never blocks the run.

A write that fails (a full disk) raises its :class:`OSError` from the call that meets it, and
:meth:`RunLogger.close` still closes every writer; :func:`writer_thread_errors` keeps such a
failure on TensorBoard's writer thread from being printed as that thread's traceback.
"""

from __future__ import annotations

import contextlib
import csv
import math
import netrc
import os
import sys
import threading
from collections import deque
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pome_cli.runs import formatting
from pome_cli.runs.checkpoint import atomic_write_text
from pome_cli.runs.metrics import METRIC_COLUMNS, check_keys

EPISODE_COLUMNS = ("global_step", "score", "length")
"""The columns of ``episodes.csv``, in order."""

SUCCESS_COLUMN = "success"
"""The column ``episodes.csv`` adds after :data:`EPISODE_COLUMNS` where the env reports each
game's success (MiniGrid: it terminated with a positive reward), 1 or 0."""


def _keep_rows_until(path: Path, columns: tuple[str, ...], last_step: int) -> None:
    """Rewrites a CSV keeping the well-formed rows with ``global_step <= last_step``, under
    the header ``columns`` (a column the file was written without is ``nan`` in its rows)."""
    if not path.exists():
        return
    kept = []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        width = len(reader.fieldnames or ())
        for row in reader:
            try:
                complete = len(row) == width and None not in row.values()
                if complete and int(float(row["global_step"])) <= last_step:
                    kept.append(row)
            except (KeyError, TypeError, ValueError):
                continue
    lines = [",".join(columns)] + [",".join(str(r.get(c, "nan")) for c in columns) for r in kept]
    atomic_write_text(path, "\n".join(lines) + "\n")


def _have_wandb_credentials() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc().authenticators("api.wandb.ai") is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False

class RunLogger:
    """Writes the run's metrics and finished games; ``resume_step`` trims rows past it;
    ``success_column``: ``episodes.csv`` has the :data:`SUCCESS_COLUMN`."""

    def __init__(
        self,
        run_dir: Path,
        *,
        config: dict[str, Any],
        run_name: str,
        track: bool = False,
        tensorboard: bool = True,
        resume_step: int | None = None,
        success_column: bool = False,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.success_column = success_column
        episode_columns = EPISODE_COLUMNS + ((SUCCESS_COLUMN,) if success_column else ())
        self.metrics_path = self.run_dir / "metrics.csv"
        self.episodes_path = self.run_dir / "episodes.csv"
        if resume_step is not None:
            _keep_rows_until(self.metrics_path, METRIC_COLUMNS, resume_step)
            _keep_rows_until(self.episodes_path, episode_columns, resume_step)
        self._tb: Any = None
        self._wandb: Any = None
        self._metrics = self._open(self.metrics_path, METRIC_COLUMNS)
        try:
            self._episodes = self._open(self.episodes_path, episode_columns)
        except BaseException:
            self._metrics.close()
            raise
        try:
            if tensorboard:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.run_dir / "tensorboard"))
            if track:
                self._wandb = self._start_wandb(config, run_name,
                                                resuming=resume_step is not None)
        except BaseException:
            with contextlib.suppress(OSError):
                self.close()
            raise

    def recent_scores(self, window: int = 100) -> list[float]:
        """The raw scores of the last ``window`` games already in ``episodes.csv`` (after a
        resume's trim): what the recent-score display starts from."""
        scores: deque[float] = deque(maxlen=window)
        self._episodes.flush()
        with self.episodes_path.open(newline="") as f:
            for row in csv.DictReader(f):
                with contextlib.suppress(KeyError, TypeError, ValueError):
                    scores.append(float(row["score"]))
        return list(scores)

    @staticmethod
    def _open(path: Path, columns: tuple[str, ...]) -> Any:
        fresh = not path.exists() or path.stat().st_size == 0
        f = path.open("a", newline="")
        if fresh:
            f.write(",".join(columns) + "\n")
            f.flush()
        return f

    def _start_wandb(self, config: dict[str, Any], run_name: str, *, resuming: bool) -> Any:
        """A W&B run with the run directory's id: a new one, or (``resuming``) the same run
        continued (``resume="allow"``, which a fresh run does not pass)."""
        try:
            import wandb
        except ImportError:
            print("warning: wandb is not installed; --track ignored", file=sys.stderr)
            return None
        mode = os.environ.get("WANDB_MODE") or (
            "online" if _have_wandb_credentials() else "offline"
        )
        run_id = "".join(c if c.isalnum() else "-" for c in self.run_dir.name)[-64:]
        for attempt in (mode, "offline"):
            try:
                return wandb.init(
                    project=config.get("wandb_project", "pome"),
                    entity=config.get("wandb_entity"),
                    name=run_name,
                    id=run_id,
                    resume="allow" if resuming else None,
                    dir=str(self.run_dir),
                    config=config,
                    mode=attempt,
                    settings=wandb.Settings(init_timeout=60, silent=True),
                )
            except Exception as exc:  # wandb raises its own errors and network ones
                print(f"warning: wandb ({attempt}) failed to start: {exc}", file=sys.stderr)
                if attempt == "offline":
                    return None
        return None

    def log_episode(
        self, global_step: int, score: float, length: int, success: bool | None = None
    ) -> None:
        """One finished game's row; ``success`` is written where the file has its column
        (``nan`` when not given), else ignored."""
        row = f"{global_step},{formatting.exact(float(score))},{int(length)}"
        if self.success_column:
            row += ",nan" if success is None else f",{int(bool(success))}"
        self._episodes.write(row + "\n")
        if self._tb is not None:
            self._tb.add_scalar("charts/episodic_return", score, global_step)
            self._tb.add_scalar("charts/episodic_length", length, global_step)

    def log_iteration(self, metrics: Mapping[str, Any]) -> None:
        """Writes one iteration's record (an :class:`~pome_cli.runs.metrics.IterationMetrics`,
        or a mapping with exactly its names: a missing or unknown one raises ``ValueError``)."""
        check_keys(metrics)
        self._metrics.write(",".join(formatting.exact(metrics[c]) for c in METRIC_COLUMNS))
        self._metrics.write("\n")
        self._metrics.flush()
        self._episodes.flush()
        step = int(metrics["global_step"])
        scalars = {
            k: float(v)
            for k, v in metrics.items()
            if k not in ("global_step", "iteration") and isinstance(v, (int, float))
            and not math.isnan(float(v))
        }
        if self._tb is not None:
            for k, v in scalars.items():
                if k not in ("charts/episodic_return", "charts/episodic_length"):
                    self._tb.add_scalar(k, v, step)
        if self._wandb is not None:
            self._wandb.log({**scalars, "global_step": step}, step=step)

    def close(self) -> None:
        """Closes every writer, even where one fails; then raises the first failure."""
        closers = [self._metrics.close, self._episodes.close]
        if self._tb is not None:
            closers.append(self._tb.close)
        if self._wandb is not None:
            closers.append(self._wandb.finish)
        failure: BaseException | None = None
        for close in closers:
            try:
                close()
            except Exception as exc:  # a full disk fails the flush of each
                failure = failure or exc
        if failure is not None:
            raise failure


@contextlib.contextmanager
def writer_thread_errors() -> Iterator[list[OSError]]:
    """For the ``with`` block, an :class:`OSError` that ends TensorBoard's writer thread (a
    full disk, a directory made read-only) goes into the list it gives instead of being
    printed as that thread's traceback: the run reports it in one line (its main thread meets
    the same error at its next TensorBoard write). Any other thread's exception goes to the
    hook there was before, which is put back after the block."""
    previous = threading.excepthook
    caught: list[OSError] = []

    def hook(args: threading.ExceptHookArgs) -> None:
        thread_module = type(args.thread).__module__ if args.thread is not None else ""
        if isinstance(args.exc_value, OSError) and thread_module.startswith("tensorboard."):
            caught.append(args.exc_value)
            return
        previous(args)

    threading.excepthook = hook
    try:
        yield caught
    finally:
        threading.excepthook = previous
