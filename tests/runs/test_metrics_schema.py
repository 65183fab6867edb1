"""One metrics schema: the record the learner fills is the one metrics.csv, TensorBoard, W&B,
the progress display and ``on_iteration`` read; a renamed or missing metric fails, never NaN."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest

from pome_cli.runs import formatting
from pome_cli.runs.metrics import KEYS, METRIC_COLUMNS, IterationMetrics
from pome_cli.runs.progress import TrainingProgress
from pome_cli.runs.run_logger import RunLogger

PUBLISHED_COLUMNS = (
    "global_step", "iteration",
    "charts/SPS", "charts/learning_rate", "charts/clip_coef", "charts/episodic_return",
    "charts/episodic_length",
    "losses/value_loss", "losses/policy_loss", "losses/entropy", "losses/old_approx_kl",
    "losses/approx_kl", "losses/clipfrac", "losses/explained_variance", "losses/kl_penalty",
    "pome/bonus_mean", "pome/bonus_abs_mean", "pome/discrepancy_median", "pome/alpha",
    "pome/model_loss", "pome/reward_model_loss", "pome/model_train_loss",
    "time/rollout_s", "time/env_s", "time/policy_s", "time/advantages_s",
    "time/model_train_s", "time/update_s",
    "charts/forced_share",
    "pome/bonus_to_td_ratio", "pome/clip_share", "pome/reward_discrepancy",
    "pome/value_discrepancy",
    "time/model_fit_wait_s",
)
"""The header of metrics.csv that users' plots read: the names and their order are fixed."""


def a_record(**changes: float) -> IterationMetrics:
    """A record whose i-th field is ``i + 0.5`` (counters: integers), with ``changes``."""
    values: dict[str, float] = {f.name: i + 0.5 for i, f in enumerate(fields(IterationMetrics))}
    values.update(global_step=1024, iteration=2)
    values.update(changes)
    return IterationMetrics(**values)  # type: ignore[arg-type]


def test_metrics_csv_keeps_its_published_columns() -> None:
    assert METRIC_COLUMNS == PUBLISHED_COLUMNS
    assert list(KEYS) == [*PUBLISHED_COLUMNS, "recent_score"]  # shown and sent, not in the CSV


def test_a_record_is_a_mapping_by_logged_name() -> None:
    record = a_record(sps=321.0)
    assert record["charts/SPS"] == record.sps == 321.0
    assert list(record) == list(KEYS) and len(record) == len(KEYS)
    assert dict(record)["time/env_s"] == record.env_s
    with pytest.raises(KeyError):
        record["sps"]  # the attribute name is no logged name


def test_a_record_without_a_field_or_with_a_renamed_one_cannot_be_built() -> None:
    values = {f.name: 0.0 for f in fields(IterationMetrics)}
    del values["env_s"]
    with pytest.raises(TypeError):
        IterationMetrics(**values)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        IterationMetrics(**values, env_seconds=0.0)  # type: ignore[arg-type]


def new_logger(run_dir: Path) -> RunLogger:
    return RunLogger(run_dir, config={}, run_name="t", tensorboard=False)


def test_the_logger_writes_a_record_in_column_order(tmp_path: Path) -> None:
    record = a_record()
    logger = new_logger(tmp_path)
    logger.log_iteration(record)
    logger.log_iteration(dict(record))  # a mapping with exactly the names is accepted too
    logger.close()
    header, *rows = (tmp_path / "metrics.csv").read_text().splitlines()
    assert header == ",".join(PUBLISHED_COLUMNS)
    expected = ",".join(formatting.exact(record[c]) for c in PUBLISHED_COLUMNS)
    assert rows == [expected, expected] and "nan" not in expected


@pytest.mark.parametrize("change", ["renamed", "missing", "unknown"])
def test_the_logger_refuses_a_missing_or_unknown_name(tmp_path: Path, change: str) -> None:
    record = dict(a_record())
    if change == "renamed":
        record["time/env_seconds"] = record.pop("time/env_s")
    elif change == "missing":
        del record["losses/value_loss"]
    else:
        record["losses/new_metric"] = 1.0
    logger = new_logger(tmp_path)
    try:
        with pytest.raises(ValueError, match="fields of IterationMetrics"):
            logger.log_iteration(record)
    finally:
        logger.close()
    assert (tmp_path / "metrics.csv").read_text().splitlines() == [",".join(PUBLISHED_COLUMNS)]


def test_the_progress_display_reads_the_record(capsys: pytest.CaptureFixture[str]) -> None:
    progress = TrainingProgress(2048, 0, title="CartPole-v1")
    assert not progress.interactive  # under pytest: plain lines on stderr
    progress.update(a_record(global_step=2048, sps=512.0, recent_score=21.5, alpha=0.1))
    line = capsys.readouterr().err.strip()
    assert line == ("[CartPole-v1] step 2,048/2,048 | 512 SPS | score 21.5 | α 0.100 | "
                    "ETA 00:00:00")
