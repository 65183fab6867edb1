"""What users see and keep: env ids, run-directory modes, the progress display, the help.

* One canonical id per game (the README's ``Seaquest``) in what is stored, in suggestions and
  in the report, whatever spelling ``--env`` got.
* Run directories and their files get the modes the user's umask gives, not 0700/0600.
* The live bar and the plain lines write steps and the ETA alike.
* ``precision``'s doc says what bf16 autocast covers in the code.
* ``pome --help`` lists every command with its whole description.
"""

from __future__ import annotations

import io
import math
import os
import re
import stat
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path

import pytest
import yaml
from rich.console import Console

from pome_cli.envs.factory import canonical_env_id, paper_games, resolve_env
from pome_cli.runs import config as C
from pome_cli.runs import formatting
from pome_cli.runs.errors import UserError
from pome_cli.runs.layout import CONFIG_FILE
from pome_cli.runs.metrics import METRIC_COLUMNS, IterationMetrics
from pome_cli.runs.progress import TrainingProgress
from pome_cli.runs.run_dir import create_run_dir
from tests.helpers import pome_in_process

SEAQUEST_ALIASES = ("Seaquest", "seaquest", "Seaquest-v4", "Seaquest-v0",
                    "SeaquestNoFrameskip-v4", "SeaquestDeterministic-v4", "ALE/Seaquest-v5")
"""Every spelling of Seaquest that ``--env`` accepts."""


def error_line(*args: str) -> str:
    """The one ``error:`` line of ``pome ARGS`` (exit code 2)."""
    code, _, err = pome_in_process(*args)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (code, err)
    return lines[0]


def suggestions(line: str) -> list[str]:
    """The names of a "(did you mean 'a' or 'b'?)"."""
    match = re.search(r"\(did you mean (.*)\?\)", line)
    assert match is not None, line
    return re.findall(r"'([^']*)'", match.group(1))


# ------------------------------------------------------------------------------ env ids
def test_a_mistyped_game_is_suggested_in_the_readme_form_once() -> None:
    line = error_line("run", "--preset", "atari-ppo", "--env", "Seaquets", "--dry-run")
    assert "unknown environment 'Seaquets'" in line
    assert suggestions(line) == ["Seaquest"], line


@pytest.mark.parametrize("typo", ["seaquets", "Seaquets-v4", "SeaquetsNoFrameskip-v4",
                                  "ALE/Seaquets-v5", "MontezumasRevenge", "Breakot"])
def test_suggestions_are_canonical_ids_one_per_game(typo: str) -> None:
    with pytest.raises(UserError) as caught:
        resolve_env(typo)
    names = suggestions(str(caught.value))
    assert names and all(canonical_env_id(n) == n for n in names), names
    games = [resolve_env(n).id for n in names if not n.startswith("MinAtar/")]
    assert len(games) == len(set(games)), names
    assert any(n in paper_games() for n in names), names


def test_gymnasium_typos_still_suggest_gymnasium_ids() -> None:
    with pytest.raises(UserError, match="did you mean 'CartPole-v1'"):
        resolve_env("CartPol-v1")


@pytest.mark.parametrize("alias", SEAQUEST_ALIASES)
def test_every_spelling_of_a_game_resolves_to_one_id(alias: str) -> None:
    assert canonical_env_id(alias) == "Seaquest"
    spec = resolve_env(alias)
    assert (spec.family, spec.name, spec.display, spec.id) == (
        "atari", "seaquest", "Seaquest", "Seaquest")
    assert C.resolve("atari-ppo", [], {"env.id": alias}).env.id == "Seaquest"
    assert C.resolve("atari-ppo", [f"env.id={alias}"]).env.id == "Seaquest"


def test_every_paper_game_is_its_own_canonical_id() -> None:
    for game in paper_games():
        assert canonical_env_id(game) == game
        assert canonical_env_id(resolve_env(game).name) == game  # its ROM id


@pytest.mark.parametrize("name, canonical", [
    ("MinAtar/Breakout-v1", "MinAtar/Breakout-v1"), ("minatar/breakout", "MinAtar/Breakout-v1"),
    ("MinAtar/space_invaders-v0".replace("_", ""), "MinAtar/SpaceInvaders-v0"),
    ("CartPole-v1", "CartPole-v1"), ("Acrobot-v1", "Acrobot-v1"),
    ("NoSuchEnv-v0", "NoSuchEnv-v0"),  # unknown: kept, refused when the env is built
])
def test_minatar_ids_are_completed_and_gymnasium_ids_kept(name: str, canonical: str) -> None:
    assert canonical_env_id(name) == canonical
    assert C.resolve(None, [], {"env.id": name}).env.id == canonical  # no preset: any family


def test_a_run_directory_stores_the_canonical_id(tmp_path: Path) -> None:
    cfg = C.resolve("atari-nondecay", [], {"env.id": "SeaquestNoFrameskip-v4"})
    path = create_run_dir(tmp_path / "run", cfg)
    assert yaml.safe_load((path / CONFIG_FILE).read_text())["env"]["id"] == "Seaquest"
    assert C.to_dict(cfg)["env"]["id"] == "Seaquest"  # what a checkpoint stores


def test_the_dry_run_of_an_alias_shows_the_canonical_id() -> None:
    code, out, err = pome_in_process("run", "--preset", "atari-ppo", "--env", "Seaquest-v4",
                                     "--dry-run", "env.num_envs=1", "ppo.num_minibatches=1")
    assert code == 0, err
    config = yaml.safe_load(out.split("# derived:")[0])
    assert config["env"]["id"] == "Seaquest"
    assert "env Seaquest (atari" in out


def test_an_old_run_directory_and_checkpoint_read_as_the_canonical_id(tmp_path: Path) -> None:
    old = C.to_dict(C.resolve("atari-ppo"))
    old["env"]["id"] = "Seaquest-v4"  # as pome run stored it before
    run = tmp_path / "old-run"
    (run / "checkpoints").mkdir(parents=True)
    (run / CONFIG_FILE).write_text(yaml.safe_dump(old))
    assert C.from_dict(old).env.id == "Seaquest"
    code, out, err = pome_in_process("config", "diff", str(run), "atari-ppo")
    assert code == 0, err
    assert out.strip() == f"{run} and atari-ppo resolve to the same config"


def _hand_made_run(root: Path, env_dir: str, seed: int, env_id: str) -> None:
    path = root / "atari-ppo" / env_dir / f"seed{seed}"
    (path / "checkpoints").mkdir(parents=True)
    data = C.to_dict(C.resolve("atari-ppo", [], {"seed": seed}))
    data["env"]["id"] = env_id
    (path / CONFIG_FILE).write_text(yaml.safe_dump(data))
    (path / "episodes.csv").write_text("global_step,score,length\n100,10.0,5\n200,20.0,5\n")
    row = ["1024", "1"] + ["nan"] * (len(METRIC_COLUMNS) - 2)
    (path / "metrics.csv").write_text(",".join(METRIC_COLUMNS) + "\n" + ",".join(row) + "\n")
    (path / "checkpoints" / "final.pt").write_bytes(b"")


def test_the_report_counts_an_alias_directory_as_the_same_game(tmp_path: Path) -> None:
    from pome_cli.experiments.report import build_report

    _hand_made_run(tmp_path, "Seaquest", 1, "Seaquest")
    _hand_made_run(tmp_path, "Seaquest-v4", 2, "Seaquest-v4")
    report = build_report(tmp_path, paper="none")
    assert [(c.env, c.preset) for c in report.cells] == [("Seaquest", "atari-ppo")]
    assert [r.seed for r in report.cells[0].finished] == [1, 2]


# ---------------------------------------------------------------------------- umask modes
@pytest.fixture(params=[0o022, 0o027])
def umask(request: pytest.FixtureRequest) -> Iterator[int]:
    """The process's umask set to the parameter for the test."""
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_a_run_directory_gets_the_umask_modes(tmp_path: Path, umask: int) -> None:
    path = create_run_dir(tmp_path / "runs" / "run", C.resolve("cartpole-ppo"))
    dirs, files = 0o777 & ~umask, 0o666 & ~umask
    assert (oct(mode(path)), oct(mode(path / "checkpoints"))) == (oct(dirs), oct(dirs))
    assert oct(mode(path / CONFIG_FILE)) == oct(files)
    assert not list(path.parent.glob(".*.tmp"))


def test_the_logs_keep_the_umask_mode_when_a_resume_trims_them(
    tmp_path: Path, umask: int
) -> None:
    from pome_cli.runs.run_logger import RunLogger

    path = create_run_dir(tmp_path / "run", C.resolve("cartpole-ppo"))
    row = ["2048", "2"] + ["0.5"] * (len(METRIC_COLUMNS) - 2)
    (path / "metrics.csv").write_text(",".join(METRIC_COLUMNS) + "\n" + ",".join(row) + "\n")
    (path / "episodes.csv").write_text("global_step,score,length\n1500,1.0,9\n")
    logger = RunLogger(path, config={}, run_name="run", tensorboard=False, resume_step=1024)
    logger.close()
    assert (path / "metrics.csv").read_text().splitlines() == [",".join(METRIC_COLUMNS)]
    for name in ("metrics.csv", "episodes.csv"):
        assert oct(mode(path / name)) == oct(0o666 & ~umask), name


# ------------------------------------------------------------------------------- progress
def a_record(step: int, sps: float, seconds: float | None = None) -> IterationMetrics:
    """A record at ``step``; its rollout and update took ``seconds`` (default: the steps at
    ``sps``)."""
    if seconds is None:
        seconds = step / sps if sps > 0 else 0.0
    values: dict[str, float] = {f.name: 0.5 for f in fields(IterationMetrics)}
    values.update(global_step=step, iteration=3, sps=sps, recent_score=21.5, alpha=0.1,
                  rollout_s=seconds / 2, update_s=seconds / 2)
    return IterationMetrics(**values)  # type: ignore[arg-type]


def shown(interactive: bool, total: int, record: IterationMetrics) -> str:
    """What ``TrainingProgress`` writes for ``record``, after a first iteration (which only
    starts the rate) at ``record``'s SPS: the bar's last frame, or its last line."""
    out = io.StringIO()
    console = Console(file=out, force_terminal=interactive, width=200, color_system=None)
    now = [0.0]
    progress = TrainingProgress(total, 0, title="Seaquest", console=console,
                                clock=lambda: now[0])
    assert progress.interactive is interactive
    first = min(1_024, record.global_step)
    with progress:
        progress.update(a_record(first, record.sps))
        now[0] = (record.global_step - first) / record.sps if record.sps > 0 else 10.0
        progress.update(record)
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.getvalue()).split("\r")[-1].strip()
    return text.splitlines()[-1]


@pytest.mark.parametrize("step, sps, eta", [(199_680, 512.0, "05:19:01"),
                                            (10_000_000, 512.0, "00:00:00"),
                                            (1_024, 0.0, "—")])
def test_the_bar_and_the_lines_write_steps_and_eta_alike(step: int, sps: float, eta: str) -> None:
    record = a_record(step, sps)
    bar, line = shown(True, 10_000_000, record), shown(False, 10_000_000, record)
    for text in (bar, line):
        assert f"{step:,}/10,000,000" in text, text
        assert re.findall(r"ETA (\S+)", text) == [eta], text
        assert f"{sps:,.0f} SPS" in text or sps == 0, text
    assert line.startswith("[Seaquest] step ")


def test_the_eta_comes_from_the_iterations_not_from_start_up(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``charts/SPS`` counts start-up (1 SPS here); the ETA does not: warming up at the first
    iteration, then the steps over the time since it ended."""
    now = [100.0]
    monkeypatch.setattr("pome_cli.runs.progress.time.monotonic", lambda: now[0])
    out = io.StringIO()
    console = Console(file=out, force_terminal=False, width=200, color_system=None)
    progress = TrainingProgress(1_025_024, 0, title="Breakout", console=console)
    with progress:
        progress.update(a_record(1_024, sps=1.0, seconds=2.0))  # 512 steps/s
        now[0] = 112.0  # 12 s on: past the plain lines' 10 s spacing
        progress.update(a_record(13_312, sps=1.5, seconds=2.0))  # 12,288 steps in 12 s
    first, second = re.findall(r"ETA (\S+)", out.getvalue())
    assert first == "—"
    assert second == formatting.clock((1_025_024 - 13_312) / 1_024) == "00:16:28"


def test_one_eta_function() -> None:
    assert formatting.eta(43_747 * 10, 10.0) == formatting.clock(43_747) == "12:09:07"
    assert formatting.eta(-5, 10.0) == "00:00:00"
    assert formatting.eta(100, 0.0) == formatting.eta(100, float("nan")) == "—"
    assert formatting.progress(199_680, 10_000_000) == "199,680/10,000,000"


# ------------------------------------------------------------------------------ precision
def test_the_precision_doc_says_what_bf16_autocast_covers() -> None:
    import numpy as np
    import torch
    from gymnasium import spaces
    from torch import nn

    from pome_cli.learning.agents import build_agent
    from wrappers.models import FrameDynamicsModel, VectorDynamicsModel

    doc = " ".join(C.field_docs()["precision"].split())
    assert "matmul" not in doc
    for claim in ("agent's convolutions", "whole dynamics model", "linear layers",
                  "dense layers and heads", "fp32"):
        assert claim in doc, doc

    def dtypes(model: nn.Module, *inputs: torch.Tensor) -> dict[str, set[torch.dtype]]:
        seen: dict[str, set[torch.dtype]] = {"Conv2d": set(), "Linear": set()}

        def record(module: nn.Module, _: object, output: torch.Tensor) -> None:
            seen["Conv2d" if isinstance(module, nn.Conv2d) else "Linear"].add(output.dtype)

        hooks = [m.register_forward_hook(record) for m in model.modules()
                 if isinstance(m, (nn.Conv2d, nn.Linear))]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            model(*inputs)
        for hook in hooks:
            hook.remove()
        return seen

    frames = torch.zeros(2, 4, 84, 84, dtype=torch.uint8)
    agent = build_agent(spaces.Box(0, 255, (4, 84, 84), np.uint8), spaces.Discrete(6))
    assert dtypes(agent, frames) == {"Conv2d": {torch.bfloat16}, "Linear": {torch.float32}}
    mlp = build_agent(spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(2))
    assert dtypes(mlp, torch.zeros(2, 4)) == {"Conv2d": set(), "Linear": {torch.float32}}
    actions = torch.zeros(2, dtype=torch.long)
    vector = VectorDynamicsModel(4, 2, discrete_actions=True)
    assert dtypes(vector, torch.zeros(2, 4), actions)["Linear"] == {torch.bfloat16}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, reward = FrameDynamicsModel((4, 84, 84), 6)(frames, actions)
    assert reward.dtype == torch.bfloat16  # its reward head, a linear layer


# ----------------------------------------------------------------------------------- help
@pytest.mark.parametrize("columns", ["80", "60", "200"])
@pytest.mark.parametrize("group", [(), ("config",), ("presets",)])
def test_help_lists_every_command_with_its_whole_description(
    monkeypatch: pytest.MonkeyPatch, columns: str, group: tuple[str, ...]
) -> None:
    from pome_cli.cli.app import app

    monkeypatch.setenv("COLUMNS", columns)
    code, out, err = pome_in_process(*group, "--help")
    assert code == 0, err
    listed = out.split("\nCommands:\n")[1]  # the usage line ends in "[ARGS]..."
    assert "..." not in listed and "…" not in listed, out
    typer_app = app
    for name in group:
        typer_app = next(g.typer_instance for g in typer_app.registered_groups if g.name == name)
    text = " ".join(listed.split())
    for command in typer_app.registered_commands:
        first = (command.callback.__doc__ or "").strip().split("\n\n")[0]
        assert " ".join(first.split()) in text, (command.name, out)


@pytest.mark.parametrize("seconds, text", [(0, "00:00:00"), (43_747, "12:09:07"),
                                           (86_400 + 3_661, "1d 01:01:01"),
                                           (float("nan"), "—"), (math.inf, "—")])
def test_eta_is_a_clock(seconds: float, text: str) -> None:
    assert formatting.clock(seconds) == text
