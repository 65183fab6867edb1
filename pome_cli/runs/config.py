"""The typed configuration of ``pome run``: one schema, presets merged over it, overrides.

Resolution order (later wins): the schema's defaults, ``presets/<name>.yaml`` or a config
file of one's own (``*.yaml``), each over its ``base:`` chain, the CLI's options (``--env``,
``--seed``, ...), then ``KEY=VALUE`` dotlist overrides. Derived sizes (``batch_size``,
``minibatch_size``, ``num_iterations``) are properties of :class:`Config`, never set.

Presets inherit as config files do: ``presets/atari-nondecay.yaml`` is ``base: _atari``, its
description and its ``pome.*`` lines. A preset whose name starts with ``_`` is a base (one
environment family's protocol): presets and config files build on it, ``pome presets`` does
not list it and ``pome run`` refuses it, since a run of a base would be no variant of the
paper's and its run directories would match no preset in a report.

The allowed names of ``pome.target`` are the wrapper's own (:data:`wrappers.TARGETS`), so a
target added there is accepted, and suggested, here.
"""

from __future__ import annotations

import ast
import inspect
import itertools
import json
import math
from dataclasses import dataclass, field, fields, is_dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pome_cli.runs.errors import UserError
from pome_cli.runs.layout import CONFIG_FILE, RunLayout
from pome_cli.runs.suggest import did_you_mean
from wrappers.choices import FRAME_PREDICTIONS, MODEL_OBJECTIVES, TARGETS

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable  # Python 3.11+; only for type checkers

DEFAULT_PRESET = "atari-nondecay"
"""The preset of a bare ``pome run``."""
CONFIG_SUFFIXES = (".yaml", ".yml")
"""A ``--preset``/``--presets`` item ending in one of these is a config file, not a preset."""
BASE_KEY = "base"
"""The key of a config file naming what it builds on: a preset, or a file beside it."""
DERIVED_KEYS = ("batch_size", "minibatch_size", "num_iterations", "planned_timesteps")
"""Properties of :class:`Config`, computed from other keys; a config never sets them."""
BASE_PREFIX = "_"
"""A preset whose name starts with this is a base: others build on it, it is not run."""

SCHEDULES = ("constant", "linear")
"""``ppo.clip_schedule`` and ``pome.alpha_schedule``: held, or annealed linearly to 0."""
PRECISIONS = ("fp32", "bf16", "auto")
"""``precision``: fp32, bf16 autocast, or bf16 where the hardware has it natively."""
DEVICES = ("auto", "cpu", "cuda")
"""``device``, besides ``cuda:N``."""
VECTORIZATIONS = ("sync", "async")
"""``env.vectorization`` of Gymnasium envs."""
COMPILE_MODES = ("none", "default", "reduce-overhead", "auto")
"""``compile``: eager, ``torch.compile`` (inductor), ``torch.compile`` with CUDA graphs, or
inductor where it can generate code (a C++ compiler on the CPU, Triton on CUDA), else eager."""


@dataclass
class EnvConfig:
    """Which environment, and how it is vectorised and preprocessed."""

    id: str = "Seaquest"
    """Atari game (paper name ``Seaquest``; ``seaquest``, ``Seaquest-v4``, ``ALE/Seaquest-v5``
    ... are stored as it), MinAtar id, or Gymnasium id."""
    num_envs: int = 8
    """Parallel environments (ppo2's actors)."""
    num_threads: int = 0
    """Atari: emulator threads (0: one per CPU core, at most num_envs)."""
    frame_skip: int = 4
    """Atari: emulator frames per agent step (actions repeat, the last two frames max-pooled)."""
    frame_stack: int = 4
    """Atari: 84x84 grayscale frames stacked into one observation."""
    noop_max: int = 30
    """Atari: up to this many no-op actions at the start of each game."""
    max_episode_frames: int | None = None
    """Atari: emulator frames per game before it is truncated; null: NoFrameskip-v4's cap."""
    repeat_action_probability: float = 0.0
    """Atari: sticky-action probability (ppo2 and the paper: 0)."""
    clip_rewards: bool = True
    """Atari: learn from sign(reward); logged scores stay raw game points."""
    life_loss_terminal: bool = True
    """Atari: a lost life ends the bootstrapping chain (the game itself goes on)."""
    fire_on_life_loss: bool = False
    """Atari: after a lost life force NOOP, FIRE, 2 in FIRE games (ppo2's FireResetEnv)."""
    max_episode_steps: int | None = None
    """Gymnasium envs: override the env's time limit (agent steps)."""
    vectorization: str = "sync"
    """Gymnasium envs: 'sync' (one process) or 'async' (a process per env)."""
    normalize_obs: bool = False
    """Vector observations: normalise by their running mean and variance (ppo2's VecNormalize),
    the statistics updated between rollouts."""
    normalize_reward: bool = False
    """Scale rewards by the running std of the discounted return (ppo2's VecNormalize)."""
    obs_clip: float = 10.0
    """Clip normalised observations to ±this."""
    reward_clip: float = 10.0
    """Clip scaled rewards to ±this."""

    def __post_init__(self) -> None:
        # One id per game, whatever spelling was given: config.yaml, the checkpoints, `config
        # diff` and the report see the canonical one (`Seaquest`, not `Seaquest-v4`).
        from pome_cli.runs.env_ids import canonical_env_id

        self.id = canonical_env_id(self.id)


@dataclass
class PPOConfig:
    """The PPO learner's hyperparameters."""

    total_timesteps: int = 10_000_000
    """Agent steps over all envs (the paper: 10M)."""
    num_steps: int = 128
    """Steps per env per rollout (the paper's horizon k)."""
    update_epochs: int = 4
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per pass."""
    gamma: float = 0.99
    """Discount factor γ."""
    gae_lambda: float = 0.95
    """GAE λ."""
    learning_rate: float = 2.5e-4
    """Adam learning rate at the start."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over training."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    clip_coef: float = 0.1
    """Surrogate clipping ε at the start."""
    clip_schedule: str = "constant"
    """'constant', or 'linear': ε annealed with the learning rate, ε·f (ppo2's Atari script)."""
    clip_vloss: bool = False
    """Clip the value loss as ppo2 does (the paper's L_v is unclipped)."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    vf_coef: float = 1.0
    """Value loss coefficient c_v."""
    kl_coef: float = 0.0
    """β of the KL penalty β·KL[π_old || π_θ] (eq. pome-obj); 0 disables it."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    target_kl: float | None = None
    """Stop an update's epochs early when approx KL exceeds this."""


@dataclass
class PomeConfig:
    """What the POME wrapper computes and how its dynamics model learns."""

    target: str = "pome"
    """Advantage target: 'pome', 'model_free' (plain PPO) or 'model_based' (Table 2)."""
    alpha: float = 0.1
    """Exploration coefficient α at the start."""
    alpha_schedule: str = "constant"
    """'constant' (non-decay) or 'linear' (anneal α to 0 over training, the decay variant)."""
    clip_bonus: bool = True
    """Clip ε − ε̄ to ±|δ| (the paper); false: the bonus is α·(ε − ε̄), an ablation."""
    model_lr: float | None = None
    """Dynamics-model learning rate; null follows ppo.learning_rate and its annealing."""
    model_epochs: int = 4
    """Passes over each rollout when training the dynamics model (0 freezes it)."""
    model_minibatches: int = 4
    """Minibatches per pass of the dynamics model."""
    model_loss_coef: float = 2.0
    """c_T: the model trains on c_T·L_T + L_r (L_r reaches only the reward head)."""
    model_max_grad_norm: float | None = 0.5
    """Clip the dynamics model's gradient norm to this, or null for no clip: its own clip, not
    ppo.max_grad_norm (0.5 measured best for the frame model: docs/results/model_clip/)."""
    frame_prediction: str = "newest"
    """Frame model: 'newest' (predict the new frame, copy the known ones) or 'all'."""
    model_objective: str = "paper"
    """'paper' (c_T·L_T summed over the state, L_r on detached features) or 'reward_driven'
    (the model of before the fidelity fix: c_T·(L_T per-cell mean + L_r), L_r reaching the
    hidden layer; an ablation, off in every paper preset)."""


@dataclass
class Config:
    """Everything ``pome run`` needs; saved as ``config.yaml`` and in every checkpoint."""

    description: str = ""
    """One line describing the preset."""
    seed: int = 1
    """Seed of the envs, the network initialisation and all sampling."""
    device: str = "auto"
    """'auto' (CUDA when present), 'cpu' or 'cuda'."""
    torch_threads: int = 0
    """torch intra-op threads (0: torch's default)."""
    track: bool = False
    """Log to Weights & Biases (offline without credentials)."""
    wandb_project: str = "pome"
    """W&B project."""
    wandb_entity: str | None = None
    """W&B entity (team or user)."""
    checkpoint_every: int = 25
    """Write checkpoints/latest.pt every this many iterations."""
    precision: str = "fp32"
    """'fp32', 'bf16' or 'auto' (bf16 where the hardware has it natively). bf16 autocast runs
    the agent's convolutions and the whole dynamics model (its convolutions and linear layers)
    in bf16; the agent's dense layers and heads, every value, advantage and loss stay fp32 (an
    MLP agent runs in fp32 throughout)."""
    channels_last: bool = True
    """Frame networks: channels-last memory layout (same math, faster CPU convolutions)."""
    compile: str = "none"
    """torch.compile of the rollout's policy forward and the update's forward and loss:
    'none' (eager), 'default' (inductor; about 35 s of compilation at the start on 2 CPU
    cores: no faster than eager for the Atari networks there, 1.7x for the MuJoCo MLPs),
    'reduce-overhead' (inductor with CUDA graphs; CUDA only) or 'auto' ('default' where a C++
    compiler and Python's headers, or on CUDA Triton, are found; else 'none')."""
    host_rollout: bool = True
    """CPU Gaussian MLP agents (the MuJoCo presets): the rollout's policy step (forward,
    sample, log-probability) in NumPy on a copy of the weights taken at each rollout's start,
    the same function to float32 rounding with a fraction of torch's per-step overhead
    (docs/results/throughput/mujoco.md); false: in torch, compiled if ``compile`` says so."""
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    pome: PomeConfig = field(default_factory=PomeConfig)

    @property
    def batch_size(self) -> int:
        """Samples per rollout: ``num_envs × num_steps``."""
        return self.env.num_envs * self.ppo.num_steps

    @property
    def minibatch_size(self) -> int:
        """Samples per minibatch."""
        return self.batch_size // self.ppo.num_minibatches

    @property
    def num_iterations(self) -> int:
        """Rollout-and-update iterations: ``total_timesteps // batch_size``."""
        return self.ppo.total_timesteps // self.batch_size

    @property
    def planned_timesteps(self) -> int:
        """The agent steps the run will take: ``num_iterations × batch_size`` (the budget
        rounded down to whole rollouts)."""
        return self.num_iterations * self.batch_size

    def __post_init__(self) -> None:
        _validate(self)


def derived_line(cfg: Config) -> str:
    """The derived sizes as one YAML comment line (``config.yaml``, dry runs, presets show)."""
    return (
        f"# derived: batch_size={cfg.batch_size} minibatch_size={cfg.minibatch_size} "
        f"num_iterations={cfg.num_iterations} planned_timesteps={cfg.planned_timesteps}\n"
    )


def rounding_note(cfg: Config) -> str | None:
    """One line when the step budget is not a whole number of rollouts, else ``None``."""
    total, planned = cfg.ppo.total_timesteps, cfg.planned_timesteps
    if planned == total:
        return None
    return (
        f"ppo.total_timesteps {total:,} → {planned:,} steps: {cfg.num_iterations:,} "
        f"iterations of {cfg.batch_size:,} (env.num_envs × ppo.num_steps)"
    )


def _validate(cfg: Config) -> None:
    def need(ok: bool, message: str) -> None:
        if not ok:
            raise UserError(f"invalid config: {message}")

    env, ppo, pome = cfg.env, cfg.ppo, cfg.pome
    need(env.num_envs >= 1, f"env.num_envs must be >= 1, got {env.num_envs}")
    need(env.obs_clip > 0, f"env.obs_clip must be > 0, got {env.obs_clip}")
    need(env.reward_clip > 0, f"env.reward_clip must be > 0, got {env.reward_clip}")
    need(env.max_episode_frames is None or env.max_episode_frames >= 1,
         f"env.max_episode_frames must be >= 1 or null, got {env.max_episode_frames}")
    need(ppo.num_steps >= 1, f"ppo.num_steps must be >= 1, got {ppo.num_steps}")
    need(ppo.update_epochs >= 1, "ppo.update_epochs must be >= 1")
    need(ppo.num_minibatches >= 1, "ppo.num_minibatches must be >= 1")
    need(
        cfg.batch_size % ppo.num_minibatches == 0,
        f"env.num_envs x ppo.num_steps = {cfg.batch_size} is not divisible by "
        f"ppo.num_minibatches = {ppo.num_minibatches}",
    )
    need(
        ppo.total_timesteps >= cfg.batch_size,
        f"ppo.total_timesteps = {ppo.total_timesteps} is less than one rollout "
        f"(env.num_envs x ppo.num_steps = {cfg.batch_size})",
    )
    for name in ("gamma", "gae_lambda"):
        value = getattr(ppo, name)
        need(0.0 <= value <= 1.0, f"ppo.{name} must be in [0, 1], got {value}")
    need(ppo.learning_rate > 0, "ppo.learning_rate must be > 0")
    need(ppo.clip_coef > 0, "ppo.clip_coef must be > 0")
    need(ppo.max_grad_norm > 0, "ppo.max_grad_norm must be > 0")
    need(ppo.kl_coef >= 0, "ppo.kl_coef must be >= 0")
    need(math.isfinite(pome.alpha) and pome.alpha >= 0, "pome.alpha must be >= 0")
    need(pome.model_epochs >= 0, "pome.model_epochs must be >= 0")
    need(pome.model_minibatches >= 1, "pome.model_minibatches must be >= 1")
    need(pome.model_max_grad_norm is None or pome.model_max_grad_norm > 0,
         f"pome.model_max_grad_norm must be > 0 or null, got {pome.model_max_grad_norm}")
    need(cfg.checkpoint_every >= 1, "checkpoint_every must be >= 1")
    for key, allowed in choices().items():
        problem = _choice_problem(key, _get(cfg, key), allowed)
        need(problem is None, problem or "")


def choices() -> dict[str, tuple[str, ...]]:
    """The allowed values of every key that names one of a few choices (``pome.target``,
    ``pome.frame_prediction`` and ``pome.model_objective`` are the wrapper's own, from the
    torch-free ``wrappers.choices``).
    """
    return {
        "device": DEVICES,
        "precision": PRECISIONS,
        "compile": COMPILE_MODES,
        "env.vectorization": VECTORIZATIONS,
        "ppo.clip_schedule": SCHEDULES,
        "pome.target": TARGETS,
        "pome.alpha_schedule": SCHEDULES,
        "pome.frame_prediction": FRAME_PREDICTIONS,
        "pome.model_objective": MODEL_OBJECTIVES,
    }


def _choice_problem(key: str, value: Any, allowed: tuple[str, ...]) -> str | None:
    """Why ``value`` is not one of ``allowed`` (with a suggestion), or ``None`` when it is."""
    if value in allowed or (key == "device" and str(value).startswith("cuda:")):
        return None
    quoted = ", ".join(f"'{a}'" for a in allowed)
    cuda_n = " (or 'cuda:N')" if key == "device" else ""
    return (f"{key} must be one of {quoted}{cuda_n}, got {value!r}"
            f"{did_you_mean(str(value), allowed)}")


def _get(cfg: Config, key: str) -> Any:
    """The value of a dotted key of ``cfg``."""
    value: Any = cfg
    for part in key.split("."):
        value = getattr(value, part)
    return value


# --------------------------------------------------------------------------- schema keys
def config_keys(schema: type = Config, prefix: str = "") -> list[str]:
    """Every dotted key of the schema, e.g. ``ppo.num_steps``."""
    keys = []
    for f in fields(schema):
        name = prefix + f.name
        default = f.default_factory() if callable(f.default_factory) else f.default  # type: ignore[misc]
        if is_dataclass(default):
            keys.extend(config_keys(type(default), name + "."))
        else:
            keys.append(name)
    return keys


@cache
def field_docs(schema: type = Config, prefix: str = "") -> dict[str, str]:
    """The one-line doc of every dotted key, read from the attribute docstrings above (what
    :func:`to_yaml` writes with ``docs``)."""
    docs: dict[str, str] = {}
    tree = ast.parse(inspect.getsource(schema))
    body = tree.body[0].body  # type: ignore[attr-defined]
    for node, nxt in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
        ):
            docs[prefix + node.target.id] = str(nxt.value.value)
    for f in fields(schema):
        default = f.default_factory() if callable(f.default_factory) else f.default  # type: ignore[misc]
        if is_dataclass(default):
            docs.update(field_docs(type(default), prefix + f.name + "."))
    return docs


def _flatten(container: Any, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    if isinstance(container, dict):
        for k, v in container.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: container}


def key_problem(key: str, where: str = "") -> str | None:
    """Why ``key`` cannot be set (unknown, a group, derived), or ``None`` when it can."""
    known = config_keys()
    if key in known:
        return None
    at = f" in {where}" if where else ""
    if key in {k.split(".")[0] for k in known if "." in k}:
        lead = f"{where}: " if where else ""
        return f"{lead}'{key}' is a group; set one of its keys, e.g. '{key}.…'"
    if key.split(".")[-1] in DERIVED_KEYS:
        return (f"'{key}'{at} is derived, not set: it follows from env.num_envs, "
                "ppo.num_steps, ppo.num_minibatches and ppo.total_timesteps")
    return f"unknown config key '{key}'{at}{did_you_mean(key, known)}"


def check_keys(values: dict[str, Any], where: str) -> None:
    """Raises :class:`UserError` for a key the schema lacks, with a suggestion."""
    for key in _flatten(values):
        problem = key_problem(key, where)
        if problem is not None:
            raise UserError(problem)


def parse_overrides(overrides: list[str]) -> DictConfig:
    """``["ppo.num_steps=64", ...]`` → a DictConfig, with clear errors for bad items."""
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise UserError(f"override '{item}' is not of the form KEY=VALUE")
    try:
        cfg = OmegaConf.from_dotlist(list(overrides))
    except OmegaConfBaseException as exc:
        raise UserError(f"cannot parse overrides: {_one_line(exc)}") from None
    check_keys(OmegaConf.to_container(cfg), "overrides")  # type: ignore[arg-type]
    return cfg


# ------------------------------------------------------------------------------- presets
def _preset_dir() -> Traversable:
    """Where the presets ship: the package data ``pome_cli.presets``."""
    return resources.files("pome_cli.presets")


def _preset_stems() -> list[str]:
    return sorted(p.name[: -len(".yaml")] for p in _preset_dir().iterdir()
                  if p.name.endswith(".yaml"))


def preset_names() -> list[str]:
    """The presets that ship with the package, sorted; the bases they build on left out."""
    return [name for name in _preset_stems() if not name.startswith(BASE_PREFIX)]


def base_names() -> list[str]:
    """The bases that ship with the package (``_atari``, ...), sorted: for ``base:`` only."""
    return [name for name in _preset_stems() if name.startswith(BASE_PREFIX)]


def load_preset(name: str) -> DictConfig:
    """The preset over its ``base:`` chain; :class:`UserError` if it does not exist or is a
    base (a base is only built on)."""
    if name in base_names():
        raise UserError(
            f"'{name}' is a base that presets build on (base: {name}), not a preset to run; "
            "known presets: " + ", ".join(preset_names())
        )
    return _load_source(_preset_source(name, preset_names()), ())


# -------------------------------------------------------------------------- config files
@dataclass(frozen=True)
class _Source:
    """One YAML layer to load: a shipped preset or a config file of one's own."""

    where: str
    """How errors name it, before ``:LINE``: the file's path, or ``presets/NAME.yaml``."""
    name: str
    """How a ``base:`` cycle names it: the file's name, or the preset's."""
    identity: str
    """What a cycle is detected by: the resolved path, or ``preset:NAME``."""
    text: str
    directory: Path | None
    """Where a relative ``base: x.yaml`` is looked up; ``None``: a preset, bases are presets."""


def _preset_source(name: str, known: list[str]) -> _Source:
    if name not in known:
        raise UserError(
            f"unknown preset '{name}'{did_you_mean(name, known)}; known presets: "
            + ", ".join(known)
        )
    text = _preset_dir().joinpath(f"{name}.yaml").read_text()
    return _Source(f"presets/{name}.yaml", name, f"preset:{name}", text, None)


def _file_source(path: Path) -> _Source:
    if not path.is_file():
        raise UserError(f"config file {path} does not exist")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read config file {path}: {_one_line(exc)}") from None
    return _Source(str(path), path.name, str(path.resolve()), text, path.parent)


def is_config_file(name: str) -> bool:
    """Whether a ``--preset``/``--presets`` item names a config file (``*.yaml``)."""
    return name.lower().endswith(CONFIG_SUFFIXES)


def source_label(name: str) -> str:
    """How run directories and reports name a source: a preset's name, a file's stem."""
    return Path(name).stem if is_config_file(name) else name


def load_source(name: str) -> DictConfig:
    """A preset (by name) or a config file (by path), its ``base:`` chain merged under it."""
    return load_config_file(Path(name)) if is_config_file(name) else load_preset(name)


def load_config_file(path: Path) -> DictConfig:
    """A config file of one's own over its ``base:`` chain; errors name the file and line."""
    return _load_source(_file_source(Path(path).expanduser()), ())


def _load_source(source: _Source, chain: tuple[_Source, ...]) -> DictConfig:
    """``source`` checked key by key and merged over its ``base:`` chain (``chain``: the
    sources that build on it, to detect a cycle)."""
    data = _parse_file(source.where, source.text)
    lines = key_lines(source.text)
    base = data.pop(BASE_KEY, None)
    _check_file_keys(source.where, data, lines)
    layer = OmegaConf.create(data)
    _check_file_types(source.where, layer, lines)
    if base is None:
        return layer
    below = _load_base(source, base, lines.get(BASE_KEY, 1), (*chain, source))
    return OmegaConf.merge(below, layer)  # type: ignore[return-value]


def _parse_file(where: str, text: str) -> dict[str, Any]:
    try:
        data = OmegaConf.to_container(OmegaConf.create(text)) if text.strip() else {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or _one_line(exc)
        raise UserError(f"{where}{line}: YAML syntax error: {problem}") from None
    except OmegaConfBaseException as exc:
        raise UserError(f"{where}: {_one_line(exc)}") from None
    if not isinstance(data, dict):
        raise UserError(f"{where}:1: a config file must be a mapping of keys to values")
    return data


def key_lines(text: str) -> dict[str, int]:
    """The 1-based line of every dotted key of a YAML mapping (``{}`` if it does not parse)."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return {}
    lines: dict[str, int] = {}

    def walk(node: Any, prefix: str) -> None:
        if not isinstance(node, yaml.MappingNode):
            return
        for key_node, value_node in node.value:
            key = f"{prefix}{key_node.value}"
            lines.setdefault(key, key_node.start_mark.line + 1)
            walk(value_node, key + ".")

    walk(root, "")
    return lines


def _line_of(key: str, lines: dict[str, int]) -> int:
    """The line of ``key``, or of its nearest parent that has one."""
    parts = key.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in lines:
            return lines[".".join(parts[:n])]
    return 1


def _check_file_keys(where: str, data: dict[str, Any], lines: dict[str, int]) -> None:
    for key in _flatten(data):
        problem = key_problem(key)
        if problem is not None:
            raise UserError(f"{where}:{_line_of(key, lines)}: {problem}")


def _check_file_types(where: str, layer: DictConfig, lines: dict[str, int]) -> None:
    try:
        OmegaConf.merge(OmegaConf.structured(Config), layer)
    except OmegaConfBaseException as exc:
        key = str(getattr(exc, "full_key", None) or "?")
        value = getattr(exc, "value", None)
        raise UserError(
            f"{where}:{_line_of(key, lines)}: {key}={value!r} has the wrong type: "
            f"{_one_line(exc)}"
        ) from None


def _load_base(source: _Source, base: Any, line: int, chain: tuple[_Source, ...]) -> DictConfig:
    """The ``base:`` of ``source`` (at ``line``), loaded over its own chain.

    A config file's base is a preset, a base or a file beside it; a preset's is a preset or a
    base. Errors are one line naming ``source`` and ``line``.
    """
    where = f"{source.where}:{line}"
    if not isinstance(base, str) or not base.strip():
        raise UserError(f"{where}: base must be a preset name or a .yaml path, got {base!r}")
    if not is_config_file(base):
        try:
            below = _preset_source(base, preset_names() + base_names())
        except UserError as exc:
            raise UserError(f"{where}: base: {exc}") from None
    elif source.directory is None:
        raise UserError(f"{where}: a preset's base must be a preset or a base, not a file ({base})")
    else:
        target = source.directory / Path(base).expanduser()
        if not target.is_file():
            raise UserError(f"{where}: base file {target} does not exist")
        below = _file_source(target)
    if below.identity in {s.identity for s in chain}:
        cycle = " -> ".join(s.name for s in (*chain, below))
        raise UserError(f"{where}: base cycle: {cycle}")
    return _load_source(below, chain)


def resolved_content(name: str) -> str:
    """A source resolved over the schema alone, as canonical JSON (what a sweep plan pins)."""
    return json.dumps(to_dict(resolve(name)), sort_keys=True, ensure_ascii=False)


def diff_source(name: str) -> str:
    """What ``pome config diff`` resolves for ``name``: a run directory means its config.yaml."""
    path = Path(name).expanduser()
    if path.is_dir():
        config = RunLayout(path).config
        if not config.is_file():
            raise UserError(f"{path} is a directory without {CONFIG_FILE} (not a run directory)")
        return str(config)
    return name


def diff_lines(a: Config, b: Config) -> list[str]:
    """``key: a → b`` for every dotted key whose value differs, sorted by key."""
    left, right = _flatten(to_dict(a)), _flatten(to_dict(b))
    return [
        f"{key}: {_scalar(left.get(key))} → {_scalar(right.get(key))}"
        for key in sorted(set(left) | set(right))
        if left.get(key) != right.get(key)
    ]


def _scalar(value: Any) -> str:
    """A value as YAML writes it (``null``, ``true``, ``''``, ``0.001``)."""
    text = yaml.safe_dump(value, default_flow_style=True, allow_unicode=True, width=1_000)
    return text.removesuffix("\n").removesuffix("\n...").strip()


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split("\n")[0].split())


def _type_error(exc: OmegaConfBaseException) -> UserError:
    key = getattr(exc, "full_key", None) or "?"
    value = getattr(exc, "value", None)
    return UserError(f"config value {key}={value!r} has the wrong type: {_one_line(exc)}")


def resolve(
    preset: str | DictConfig | None = DEFAULT_PRESET,
    overrides: list[str] | None = None,
    options: dict[str, Any] | None = None,
) -> Config:
    """Schema ← preset or config file ← CLI options ← overrides, validated, as a Config."""
    layers = [OmegaConf.structured(Config)]
    if isinstance(preset, str):
        layers.append(load_source(preset))
    elif preset is not None:
        check_keys(OmegaConf.to_container(preset), "config")  # type: ignore[arg-type]
        layers.append(preset)
    if options:
        layers.append(OmegaConf.create({k: v for k, v in _nest(options).items()}))
    if overrides:
        layers.append(parse_overrides(overrides))
    try:
        merged = OmegaConf.merge(*layers)
        return OmegaConf.to_object(merged)  # type: ignore[return-value]
    except UserError:
        raise
    except OmegaConfBaseException as exc:
        raise _type_error(exc) from None


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def to_yaml(cfg: Config, *, docs: bool = False) -> str:
    """The resolved config as YAML; with ``docs``, every key under a comment holding its
    one-line doc (``pome presets show --docs``: a commented template for a config file)."""
    text = OmegaConf.to_yaml(OmegaConf.structured(cfg))
    return _with_docs(text) if docs else text


def _with_docs(text: str) -> str:
    """``text`` (YAML of a whole config) with each key's doc as a comment line above it."""
    docs = {**_group_docs(), **field_docs()}
    key_at = {line: key for key, line in key_lines(text).items()}
    out = []
    for number, line in enumerate(text.splitlines(keepends=True), start=1):
        doc = docs.get(key_at.get(number, ""))
        if doc:
            indent = line[: len(line) - len(line.lstrip(" "))]
            out.append(f"{indent}# {' '.join(doc.split())}\n")
        out.append(line)
    return "".join(out)


def _group_docs() -> dict[str, str]:
    """The first docstring line of each group (``env``, ``ppo``, ``pome``)."""
    groups = {f.name: f.default_factory for f in fields(Config) if callable(f.default_factory)}
    return {name: (inspect.getdoc(kind) or "").split("\n")[0] for name, kind in groups.items()}


def to_dict(cfg: Config) -> dict[str, Any]:
    """The resolved config as plain containers (what checkpoints store)."""
    return OmegaConf.to_container(OmegaConf.structured(cfg))  # type: ignore[return-value]


def from_dict(data: dict[str, Any]) -> Config:
    """A :class:`Config` from :func:`to_dict`'s output (checkpoints, ``config.yaml``)."""
    return resolve(OmegaConf.create(data))
