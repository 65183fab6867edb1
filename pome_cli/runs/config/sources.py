"""Where a config's YAML comes from: the shipped presets and config files, over their bases.

A source is a preset (``presets/<name>.yaml``, the package data of the top-level package
``presets``, in a checkout as in an installed wheel) or a config file of one's own
(``*.yaml``); each may name a ``base:`` it builds on, loaded first and merged under it. A
preset whose name starts with ``_`` is a base (one environment family's protocol): presets and
config files build on it, ``pome presets`` does not list it and ``pome run`` refuses it. A
file's base is a preset, a base or a file beside it; a preset's is a preset or a base. Every
error names the file and line it is about (YAML syntax, an unknown key, a wrong type, a missing
or cyclic base) in one line.

A source's env family (:func:`source_family`) is that of the first base of
:data:`FAMILY_BASES` in its ``base:`` chain (``atari-nondecay`` → ``_atari`` → ``atari``); a
config file of one's own inherits it from what it builds on, and one with no such base (the
schema's defaults and its own keys only) has none.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pome_cli.runs.config.keys import _flatten, key_problem
from pome_cli.runs.config.schema import Config
from pome_cli.runs.errors import UserError
from pome_cli.runs.suggest import did_you_mean

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable  # Python 3.11+; only for type checkers

DEFAULT_PRESET = "atari-nondecay"
"""The preset of a bare ``pome run``."""
CONFIG_SUFFIXES = (".yaml", ".yml")
"""A ``--preset``/``--presets`` item ending in one of these is a config file, not a preset."""
BASE_KEY = "base"
"""The key of a config file naming what it builds on: a preset, or a file beside it."""
BASE_PREFIX = "_"
"""A preset whose name starts with this is a base: others build on it, it is not run."""
FAMILY_BASES: dict[str, str] = {
    "_atari": "atari",
    "_minatar": "minatar",
    "_minigrid": "minigrid",
    "_mujoco": "mujoco",
    "_cartpole": "classic_control",
}
"""The env family (a key of :data:`~pome_cli.runs.env_ids.ENV_FAMILIES`) each base is the
protocol of; whatever builds on a base, directly or through others, is for that family."""


# ------------------------------------------------------------------------------- presets
def _preset_dir() -> Traversable:
    """Where the presets ship: the package data of ``presets`` (beside ``pome_cli``)."""
    return resources.files("presets")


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
    return _preset_chain(name)[0]


def _preset_chain(name: str) -> tuple[DictConfig, tuple[str, ...]]:
    """:func:`load_preset`, and the presets and bases of its chain (:func:`_load_source`)."""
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
    return load_source_chain(name)[0]


def load_source_chain(name: str) -> tuple[DictConfig, tuple[str, ...]]:
    """:func:`load_source`, and the shipped presets and bases of its ``base:`` chain, nearest
    first (``name`` itself first when it is a preset): what :func:`chain_family` reads."""
    if is_config_file(name):
        return _load_source(_file_source(Path(name).expanduser()), ())
    return _preset_chain(name)


def load_config_file(path: Path) -> DictConfig:
    """A config file of one's own over its ``base:`` chain; errors name the file and line."""
    return _load_source(_file_source(Path(path).expanduser()), ())[0]


def _load_source(
    source: _Source, chain: tuple[_Source, ...]
) -> tuple[DictConfig, tuple[str, ...]]:
    """``source`` checked key by key and merged over its ``base:`` chain (``chain``: the
    sources that build on it, to detect a cycle), and the names of the shipped presets and
    bases among ``source`` and its chain, nearest first."""
    data = _parse_file(source.where, source.text)
    lines = key_lines(source.text)
    base = data.pop(BASE_KEY, None)
    _check_file_keys(source.where, data, lines)
    layer = OmegaConf.create(data)
    _check_file_types(source.where, layer, lines)
    shipped = (source.name,) if source.directory is None else ()
    if base is None:
        return layer, shipped
    below, below_shipped = _load_base(source, base, lines.get(BASE_KEY, 1), (*chain, source))
    return OmegaConf.merge(below, layer), (*shipped, *below_shipped)  # type: ignore[return-value]


# ------------------------------------------------------------------------------ families
def chain_family(shipped: tuple[str, ...]) -> str | None:
    """The env family of a ``base:`` chain (its shipped presets and bases, nearest first):
    that of its nearest base in :data:`FAMILY_BASES`, or ``None`` if it has none."""
    for name in shipped:
        if name in FAMILY_BASES:
            return FAMILY_BASES[name]
    return None


def source_family(name: str) -> str | None:
    """The env family a preset or config file is for (:func:`chain_family` of its chain)."""
    return chain_family(load_source_chain(name)[1])


def family_presets(family: str) -> list[str]:
    """The shipped presets made for ``family``'s envs, sorted."""
    return [name for name in preset_names() if source_family(name) == family]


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


def _load_base(
    source: _Source, base: Any, line: int, chain: tuple[_Source, ...]
) -> tuple[DictConfig, tuple[str, ...]]:
    """The ``base:`` of ``source`` (at ``line``), loaded over its own chain, and the shipped
    presets and bases of that chain (:func:`_load_source`).

    A config file's base is a preset, a base or a file beside it; a preset's is a preset or a
    base. Errors are one line naming ``source`` and ``line``.
    """
    where = f"{source.where}:{line}"
    if not isinstance(base, str) or not base.strip():
        raise UserError(f"{where}: base must be a preset name or a .yaml path, got {base!r}")
    if not is_config_file(base):
        presets, bases = preset_names(), base_names()
        if base not in presets + bases:
            files = "" if source.directory is None else "; or a .yaml file beside it"
            raise UserError(
                f"{where}: base: unknown preset or base '{base}'"
                f"{did_you_mean(base, presets + bases)}; presets: {', '.join(presets)}; "
                f"bases (what the presets build on): {', '.join(bases)}{files}"
            )
        below = _preset_source(base, presets + bases)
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



def _one_line(exc: Exception) -> str:
    """The first line of an exception's message, its whitespace collapsed."""
    return " ".join(str(exc).split("\n")[0].split())
