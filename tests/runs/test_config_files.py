"""Config files of one's own: ``pome run --config``, ``base:`` chains, round trips,
``pome sweep`` over files, and ``pome config diff``."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from pome_cli.experiments.sweep.plan import build_plan
from pome_cli.experiments.sweep.state import SweepRecord
from pome_cli.runs import config as config_mod
from pome_cli.runs.errors import UserError
from tests.helpers import pome_in_process

TINY = ["--total-timesteps", "512", "env.num_envs=2", "ppo.num_steps=128"]
"""A two-iteration CartPole run: enough to compare first iterations."""


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


# ---------------------------------------------------------------------- resolution order
def test_file_over_base_chain_under_options_and_overrides(tmp_path: Path) -> None:
    write(tmp_path / "mine.yaml", "base: cartpole-pome\ndescription: mine\npome:\n  alpha: 0.05\n")
    exp = write(tmp_path / "exp" / "a.yaml", "base: ../mine.yaml\nseed: 7\nppo:\n  gamma: 0.9\n")
    cfg = config_mod.resolve(str(exp))
    preset = config_mod.resolve("cartpole-pome")
    assert (cfg.env.id, cfg.ppo.learning_rate) == (preset.env.id, preset.ppo.learning_rate)
    assert (cfg.description, cfg.pome.alpha, cfg.seed, cfg.ppo.gamma) == ("mine", 0.05, 7, 0.9)
    cfg = config_mod.resolve(str(exp), ["pome.alpha=0.2"], {"seed": 3, "pome.alpha": 0.3})
    assert (cfg.seed, cfg.pome.alpha) == (3, 0.2)


def test_config_and_yaml_preset_dry_run_like_the_preset(tmp_path: Path) -> None:
    code, shown, _ = pome_in_process("presets", "show", "cartpole-pome")
    assert code == 0
    file = write(tmp_path / "copy.yaml", shown)
    outputs = [
        pome_in_process("run", *args, "--dry-run", "ppo.num_steps=64")
        for args in (["--preset", "cartpole-pome"], ["--config", str(file)],
                     ["--preset", str(file)])
    ]
    assert [o[0] for o in outputs] == [0, 0, 0], outputs
    assert outputs[0][1] == outputs[1][1] == outputs[2][1]


@pytest.mark.parametrize("name", config_mod.preset_names())
def test_presets_show_round_trips(tmp_path: Path, name: str) -> None:
    code, shown, _ = pome_in_process("presets", "show", name)
    assert code == 0
    file = write(tmp_path / f"{name}.yaml", shown)
    assert config_mod.resolve(str(file)) == config_mod.resolve(name)


# ------------------------------------------------------------------------------ errors
ERRORS = {
    "syntax": ("ppo:\n  num_steps: 3\n num_envs: [\n", "bad.yaml:3: YAML syntax error"),
    "unknown key": ("base: cartpole-pome\nppo:\n  num_step: 64\n",
                    "bad.yaml:3: unknown config key 'ppo.num_step' (did you mean 'ppo.num_steps'"),
    "wrong type": ("env:\n  id: CartPole-v1\nppo:\n  num_steps: lots\n",
                   "bad.yaml:4: ppo.num_steps='lots' has the wrong type"),
    "null int": ("seed: null\n", "bad.yaml:1: seed=None has the wrong type"),
    "group": ("env: 3\n", "bad.yaml:1: 'env' is a group"),
    "derived": ("description: ok\nbatch_size: 512\n", "bad.yaml:2: 'batch_size' is derived"),
    "derived nested": ("ppo:\n  minibatch_size: 4\n",
                       "bad.yaml:2: 'ppo.minibatch_size' is derived"),
    "missing base file": ("seed: 2\nbase: nope.yaml\n", "bad.yaml:2: base file"),
    "missing base preset": (
        "base: cartpol-pome\n",
        "bad.yaml:1: base: unknown preset or base 'cartpol-pome' (did you mean",
    ),
    "cycle": ("base: other.yaml\n", "other.yaml:1: base cycle: bad.yaml -> other.yaml -> bad.yaml"),
    "not a mapping": ("- 1\n- 2\n", "bad.yaml:1: a config file must be a mapping"),
}


def test_an_unknown_base_lists_presets_and_bases_apart(tmp_path: Path) -> None:
    """What a config file's ``base:`` may name: the presets, the bases they build on (apart,
    as bases), or a file beside it."""
    file = write(tmp_path / "bad.yaml", "base: nonsense\n")
    code, _, err = pome_in_process("run", "--config", str(file), "--dry-run")
    assert code == 2 and err.count("\n") == 1, err
    presets = err.split("; presets: ", 1)[1].split(";", 1)[0].split(", ")
    bases = err.split("; bases (what the presets build on): ", 1)[1].split(";", 1)[0].split(", ")
    assert presets == config_mod.preset_names()
    assert not any(name.startswith("_") for name in presets)
    assert bases == config_mod.base_names() and "_atari" in bases
    assert err.rstrip().endswith("; or a .yaml file beside it")


@pytest.mark.parametrize("case", list(ERRORS))
def test_file_errors_are_one_line_with_file_and_line(tmp_path: Path, case: str) -> None:
    text, expected = ERRORS[case]
    file = write(tmp_path / "bad.yaml", text)
    write(tmp_path / "other.yaml", "base: bad.yaml\n")
    run_dir = tmp_path / "run"
    code, out, err = pome_in_process("run", "--config", str(file), "--run-dir", str(run_dir))
    assert code == 2, (out, err)
    assert err.count("\n") == 1 and err.startswith("error: "), err
    assert expected in err, err
    assert not run_dir.exists() and "Traceback" not in err


def test_missing_config_file_and_both_sources_refused(tmp_path: Path) -> None:
    code, _, err = pome_in_process("run", "--config", str(tmp_path / "none.yaml"), "--dry-run")
    assert code == 2 and "does not exist" in err
    file = write(tmp_path / "a.yaml", "seed: 2\n")
    code, _, err = pome_in_process("run", "--config", str(file), "--preset", "cartpole-ppo")
    assert code == 2 and "not both" in err


# ---------------------------------------------------------------- run directory round trip
def first_row(run_dir: Path) -> dict[str, str]:
    with (run_dir / "metrics.csv").open() as f:
        row = next(csv.DictReader(f))
    return {k: v for k, v in row.items() if k != "charts/SPS" and not k.startswith("time/")}


def test_run_dir_config_starts_the_same_experiment(tmp_path: Path) -> None:
    first, again = tmp_path / "first", tmp_path / "again"
    code, _, err = pome_in_process("run", "--preset", "cartpole-pome", "--run-dir", str(first),
                                   *TINY)
    assert code == 0, err
    code, _, err = pome_in_process("run", "--config", str(first / "config.yaml"),
                                   "--run-dir", str(again))
    assert code == 0, err
    assert (first / "config.yaml").read_text() == (again / "config.yaml").read_text()
    assert config_mod.resolve(str(first / "config.yaml")) == config_mod.resolve(
        "cartpole-pome", ["env.num_envs=2", "ppo.num_steps=128"], {"ppo.total_timesteps": 512}
    )
    assert first_row(first) == first_row(again)
    code, out, _ = pome_in_process("config", "diff", str(first), str(again))
    assert (code, out) == (0, f"{first} and {again} resolve to the same config\n")


def test_default_run_dir_is_named_by_the_file_stem(tmp_path: Path) -> None:
    from pome_cli.runs.run_dir import default_run_dir

    cfg = config_mod.resolve("cartpole-pome")
    path = default_run_dir(cfg, str(tmp_path / "exp" / "alpha005.yaml"), "CartPole-v1")
    assert path.name.startswith("CartPole-v1__alpha005__seed1__")


# ---------------------------------------------------------------------------- config diff
def test_config_diff_lists_sorted_dotted_keys(tmp_path: Path) -> None:
    file = write(tmp_path / "a.yaml", "base: cartpole-pome\nseed: 5\npome:\n  alpha: 0.05\n")
    code, out, _ = pome_in_process("config", "diff", "cartpole-pome", str(file))
    assert (code, out) == (0, "pome.alpha: 0.1 → 0.05\nseed: 1 → 5\n")
    code, out, _ = pome_in_process("config", "diff", "cartpole-ppo", "cartpole-pome")
    lines = out.splitlines()
    assert code == 0 and lines == sorted(lines) and "pome.target: model_free → pome" in lines
    code, out, _ = pome_in_process("config", "diff", str(file), str(file))
    assert code == 0 and "same config" in out


def test_config_diff_refuses_a_directory_without_config(tmp_path: Path) -> None:
    code, _, err = pome_in_process("config", "diff", str(tmp_path), "cartpole-pome")
    assert code == 2 and "not a run directory" in err


# ---------------------------------------------------------------------------------- sweep
def sweep_args(out: Path, presets: str) -> list[str]:
    return ["sweep", "--presets", presets, "--envs", "CartPole-v1", "--seeds", "1,2",
            "--out", str(out), "--total-timesteps", "1024", "--dry-run"]


def test_sweep_plan_labels_files_by_stem_and_pins_content(tmp_path: Path) -> None:
    file = write(tmp_path / "exp" / "alpha005.yaml", "base: cartpole-pome\npome:\n  alpha: 0.05\n")
    code, out, err = pome_in_process(*sweep_args(tmp_path / "sw", f"cartpole-ppo,{file}"))
    assert code == 0, err
    assert "alpha005" in out and str(file) not in out
    plan, specs = build_plan(["cartpole-ppo", str(file)], ["CartPole-v1"], [1], 1024, [])
    assert plan.presets == ("cartpole-ppo", "alpha005")
    assert {s.key: s.source for s in specs} == {
        "cartpole-ppo/CartPole-v1/seed1": "cartpole-ppo",
        "alpha005/CartPole-v1/seed1": str(file.resolve()),
    }
    pinned = plan.to_dict()["files"]["alpha005"]
    assert pinned["path"] == str(file.resolve())
    assert pinned["config"] == config_mod.to_dict(config_mod.resolve(str(file)))


def test_sweep_refuses_two_items_with_one_stem(tmp_path: Path) -> None:
    a = write(tmp_path / "a" / "x.yaml", "seed: 1\n")
    b = write(tmp_path / "b" / "x.yaml", "seed: 2\n")
    with pytest.raises(UserError, match="share the run directories 'x/'"):
        build_plan([str(a), str(b)], ["CartPole-v1"], [1], 1024, [])


def test_sweep_refuses_an_edited_config_file(tmp_path: Path) -> None:
    file = write(tmp_path / "alpha.yaml", "base: cartpole-pome\npome:\n  alpha: 0.05\n")
    out = tmp_path / "sw"
    plan, specs = build_plan(["cartpole-ppo", str(file)], ["CartPole-v1"], [1, 2], 1024, [])
    out.mkdir()
    SweepRecord.open(out, plan, specs).save()  # what a started sweep has written
    code, _, err = pome_in_process(*sweep_args(out, f"cartpole-ppo,{file}"))
    assert code == 0, err
    write(file, "base: cartpole-pome\npome:\n  alpha: 0.2\n")
    code, _, err = pome_in_process(*sweep_args(out, f"cartpole-ppo,{file}"))
    assert code == 2 and err.count("\n") == 1, err
    assert "config file" in err and "changed since the sweep" in err
    assert "pome.alpha: 0.05 → 0.2" in err
