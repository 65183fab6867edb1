"""Presets that inherit: each shipped preset is a family base (``_atari``, ...) plus the lines
that make it its variant, and resolves to exactly what it resolved to before they inherited."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

import wrappers
import wrappers.choices
from pome_cli.runs import config as C
from pome_cli.runs.config import allowed, sources
from pome_cli.runs.config.keys import _flatten
from pome_cli.runs.errors import UserError
from tests.helpers import generous, pome_in_process
from tests.helpers import ROOT

PRESET_DIR = ROOT / "presets"
FROZEN = json.loads((ROOT / "tests" / "data" / "presets_resolved.json").read_text())
"""What every preset resolved to before presets inherited (``pome presets show``, parsed)."""
VARIANT_KEYS = ("description", "pome.target", "pome.alpha", "pome.alpha_schedule")
"""What a preset over a base may state: what tells the variants of one family apart."""


def own_keys(name: str) -> dict[str, Any]:
    """The dotted keys a shipped preset or base file writes itself, ``base`` included."""
    data = yaml.safe_load((PRESET_DIR / f"{name}.yaml").read_text()) or {}
    return _flatten(data)


# ------------------------------------------------------------------------ resolved configs
def test_every_preset_resolves_to_its_frozen_config() -> None:
    assert C.preset_names() == sorted(FROZEN)
    for name in C.preset_names():
        assert C.to_dict(C.resolve(name)) == FROZEN[name], name


@pytest.mark.parametrize("name", ["atari-nondecay", "minatar-pome", "cartpole-ppo"])
def test_presets_show_prints_the_full_resolved_config(name: str) -> None:
    code, out, err = pome_in_process("presets", "show", name)
    assert code == 0, err
    assert yaml.safe_load(out) == FROZEN[name]
    assert set(_flatten(yaml.safe_load(out))) == set(C.config_keys())
    assert out.splitlines()[-1].startswith("# derived: batch_size=")


def test_a_few_key_fields_of_the_paper_presets() -> None:
    """The Atari protocol, written out: what the base and the variants must resolve to."""
    for name in ("atari-ppo", "atari-decay", "atari-nondecay", "atari-model-based"):
        cfg = C.resolve(name)
        assert (cfg.env.id, cfg.env.num_envs, cfg.env.fire_on_life_loss) == ("Seaquest", 8, True)
        assert (cfg.ppo.total_timesteps, cfg.ppo.num_steps, cfg.ppo.num_minibatches) == (
            10_000_000, 128, 4)
        assert (cfg.ppo.learning_rate, cfg.ppo.clip_coef, cfg.ppo.clip_schedule) == (
            2.5e-4, 0.1, "linear")
        assert (cfg.ppo.vf_coef, cfg.ppo.clip_vloss, cfg.pome.model_loss_coef) == (1.0, False, 2.0)
        assert cfg.precision == "fp32"
    pome = {n: C.resolve(n).pome for n in C.preset_names()}
    assert {n: (p.target, p.alpha, p.alpha_schedule) for n, p in pome.items()} == {
        "atari-ppo": ("model_free", 0.1, "constant"),
        "atari-decay": ("pome", 0.1, "linear"),
        "atari-nondecay": ("pome", 0.1, "constant"),
        "atari-model-based": ("model_based", 0.1, "constant"),
        "cartpole-ppo": ("model_free", 0.1, "constant"),
        "cartpole-pome": ("pome", 0.1, "linear"),
        "minatar-ppo": ("model_free", 0.1, "constant"),
        "minatar-pome": ("pome", 0.1, "constant"),
        "minatar-decay": ("pome", 0.1, "linear"),
        "minigrid-ppo": ("model_free", 0.1, "constant"),
        "mujoco-ppo": ("model_free", 0.1, "constant"),
        "mujoco-pome": ("pome", 0.1, "constant"),
        "mujoco-decay": ("pome", 0.1, "linear"),
    }


# --------------------------------------------------------------------------- file shapes
def test_each_preset_is_a_base_plus_its_variant_lines() -> None:
    families = {"atari": "_atari", "minatar": "_minatar", "cartpole": "_cartpole",
                "minigrid": "_minigrid", "mujoco": "_mujoco"}
    assert C.base_names() == sorted(families.values())
    for name in C.preset_names():
        keys = own_keys(name)
        assert keys.pop(C.BASE_KEY) == families[name.split("-")[0]], name
        assert "description" in keys, f"{name} must describe itself, not inherit it"
        assert set(keys) <= set(VARIANT_KEYS), (name, sorted(set(keys) - set(VARIANT_KEYS)))


def test_no_base_states_a_description_or_a_variant_key() -> None:
    for name in C.base_names():
        assert not set(own_keys(name)) & {C.BASE_KEY, *VARIANT_KEYS}, name


def test_no_file_restates_what_it_inherits_without_saying_why(tmp_path: Path) -> None:
    """A key equal to what lies below it (its base chain over the schema) is either one of
    the variant lines of a preset or carries a comment on its line saying why it is kept."""
    for name in [*C.preset_names(), *C.base_names()]:
        text = (PRESET_DIR / f"{name}.yaml").read_text()
        keys = own_keys(name)
        below = tmp_path / f"below-{name}.yaml"  # the base chain alone, over the schema
        below.write_text(f"base: {keys.pop(C.BASE_KEY)}\n" if C.BASE_KEY in keys else "")
        inherited = _flatten(C.to_dict(C.resolve(str(below))))
        for key, value in keys.items():
            if inherited[key] != value or key in VARIANT_KEYS:
                continue
            line = text.splitlines()[C.key_lines(text)[key] - 1]
            assert "#" in line, f"presets/{name}.yaml: {key} restates {value!r} with no comment"


# ------------------------------------------------------------------------------- bases
def test_bases_are_not_listed_nor_run() -> None:
    code, out, _ = pome_in_process("presets")
    assert code == 0
    assert [line.split()[0] for line in out.splitlines()] == C.preset_names()
    with pytest.raises(UserError, match=r"'_atari' is a base that presets build on"):
        C.resolve("_atari")
    code, _, err = pome_in_process("run", "--preset", "_minatar", "--dry-run")
    assert code == 2 and err.count("\n") == 1 and "is a base" in err, err


def test_a_config_file_can_build_on_a_base(tmp_path: Path) -> None:
    file = tmp_path / "mine.yaml"
    file.write_text("base: _atari\ndescription: mine\npome:\n  alpha: 0.05\n")
    cfg = C.resolve(str(file))
    assert (cfg.ppo.clip_schedule, cfg.env.fire_on_life_loss, cfg.pome.alpha) == (
        "linear", True, 0.05)
    assert C.diff_lines(C.resolve("atari-nondecay"), cfg) == [
        "description: POME on Atari, constant α = 0.1 (Table 2, 'POME non-decay') → mine",
        "pome.alpha: 0.1 → 0.05",
    ]


# ------------------------------------------------------------- errors in a preset's chain
PRESET_ERRORS = {
    "cycle": ({"a": "base: b\ndescription: a\n", "b": "base: _c\n", "_c": "\nbase: b\n"},
              "presets/_c.yaml:2: base cycle: a -> b -> _c -> b"),
    "self": ({"a": "description: a\nbase: a\n"}, "presets/a.yaml:2: base cycle: a -> a"),
    "missing base": (
        {"a": "base: _atarri\n", "_atari": "seed: 2\n"},
        "presets/a.yaml:1: base: unknown preset or base '_atarri' (did you mean '_atari'",
    ),
    "base is a file": ({"a": "base: other.yaml\n"},
                       "presets/a.yaml:1: a preset's base must be a preset or a base, not a file"),
    "unknown key": ({"a": "base: _b\n", "_b": "ppo:\n  num_step: 3\n"},
                    "presets/_b.yaml:2: unknown config key 'ppo.num_step'"),
}


@pytest.mark.parametrize("case", list(PRESET_ERRORS))
def test_errors_in_a_preset_chain_are_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, case: str
) -> None:
    files, expected = PRESET_ERRORS[case]
    for name, text in files.items():
        (tmp_path / f"{name}.yaml").write_text(text)
    monkeypatch.setattr(sources, "_preset_dir", lambda: tmp_path)
    code, out, err = pome_in_process("presets", "show", "a")
    assert code == 2, (out, err)
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert expected in err, err


# --------------------------------------------------------------------------------- choices
def test_target_choices_come_from_the_wrapper(monkeypatch: pytest.MonkeyPatch) -> None:
    assert C.choices()["pome.target"] is wrappers.choices.TARGETS is wrappers.TARGETS
    assert C.choices()["pome.frame_prediction"] is wrappers.choices.FRAME_PREDICTIONS
    monkeypatch.setattr(allowed, "TARGETS", (*wrappers.TARGETS, "pome_plus"))
    assert C.resolve("cartpole-pome", ["pome.target=pome_plus"]).pome.target == "pome_plus"
    with pytest.raises(UserError, match=r"got 'pome_pluss' \(did you mean 'pome_plus'"):
        C.resolve("cartpole-pome", ["pome.target=pome_pluss"])


def test_importing_the_config_imports_no_torch() -> None:
    """The config's choices come from the torch-free ``wrappers.choices``: no torch for
    ``pome presets`` or ``--help``."""
    code = "import sys, pome_cli.runs.config; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=generous(120))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------------------------------ docs
def test_yaml_with_docs_reads_the_same_and_documents_every_key() -> None:
    cfg = C.resolve("minatar-pome")  # its description wraps onto a second line
    plain, documented = C.to_yaml(cfg), C.to_yaml(cfg, docs=True)
    assert yaml.safe_load(documented) == yaml.safe_load(plain)
    comments = [line.strip() for line in documented.splitlines() if line.strip().startswith("#")]
    docs = C.field_docs()
    assert len(comments) == len(docs) + 3  # one per key and per group
    assert f"# {docs['ppo.num_steps']}" in comments
    assert "# The PPO learner's hyperparameters." in comments


def test_presets_show_docs_prints_each_keys_doc() -> None:
    code, out, err = pome_in_process("presets", "show", "atari-ppo", "--docs")
    assert code == 0, err
    docs = C.field_docs()
    assert f"# {docs['ppo.clip_coef']}" in out
    assert yaml.safe_load(out) == yaml.safe_load(C.to_yaml(C.resolve("atari-ppo")))
