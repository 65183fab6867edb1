"""Resolution: a source with the CLI's options and ``KEY=VALUE`` overrides over the schema.

Resolution order (later wins): the schema's defaults, a preset or config file over its
``base:`` chain (:mod:`pome_cli.runs.config.sources`), the CLI's options (``--env``,
``--seed``, ...), then ``KEY=VALUE`` dotlist overrides; the merge is a validated
:class:`~pome_cli.runs.config.schema.Config`, and a value of the wrong type is one line naming
its key. A preset or config file built on a family's base is refused on an env of another
family (:func:`family_problem`) unless the config sets ``allow_family_mismatch``; a config
handed in whole (a run's own, read back) is not checked. Also a config read back from its
plain containers (:func:`from_dict`), and a source's resolution as canonical JSON
(:func:`resolved_content`, what a sweep plan pins).
"""

from __future__ import annotations

import json
import warnings
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pome_cli.runs.config.keys import check_keys
from pome_cli.runs.config.output import to_dict
from pome_cli.runs.config.schema import Config
from pome_cli.runs.config.sources import (
    DEFAULT_PRESET,
    _one_line,
    chain_family,
    family_presets,
    is_config_file,
    load_source_chain,
    preset_names,
    source_family,
)
from pome_cli.runs.env_ids import ENV_FAMILIES, env_family
from pome_cli.runs.errors import UserError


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


def _type_error(exc: OmegaConfBaseException) -> UserError:
    """OmegaConf's complaint about a merged value as one line naming the key."""
    key = getattr(exc, "full_key", None) or "?"
    value = getattr(exc, "value", None)
    return UserError(f"config value {key}={value!r} has the wrong type: {_one_line(exc)}")


def resolve(
    preset: str | DictConfig | None = DEFAULT_PRESET,
    overrides: list[str] | None = None,
    options: dict[str, Any] | None = None,
) -> Config:
    """Schema ← preset or config file ← CLI options ← overrides, validated, as a Config;
    :class:`UserError` also when ``preset`` names a source of one env family and the env is
    of another (:func:`family_problem`)."""
    layers = [OmegaConf.structured(Config)]
    shipped: tuple[str, ...] = ()
    if isinstance(preset, str):
        layer, shipped = load_source_chain(preset)
        layers.append(layer)
    elif preset is not None:
        check_keys(OmegaConf.to_container(preset), "config")  # type: ignore[arg-type]
        layers.append(preset)
    if options:
        layers.append(OmegaConf.create({k: v for k, v in _nest(options).items()}))
    if overrides:
        layers.append(parse_overrides(overrides))
    try:
        merged = OmegaConf.merge(*layers)
        cfg: Config = OmegaConf.to_object(merged)  # type: ignore[assignment]
    except UserError:
        raise
    except OmegaConfBaseException as exc:
        raise _type_error(exc) from None
    if isinstance(preset, str):
        problem = family_problem(cfg, preset, shipped)
        if problem is not None:
            raise UserError(problem)
    return cfg


def family_problem(cfg: Config, source: str, shipped: tuple[str, ...]) -> str | None:
    """Why ``cfg``, resolved from ``source`` (a preset or config file, ``shipped``: the
    presets and bases of its chain), is for another env family than its ``env.id``, in one
    line naming both families, the presets that fit the env and the override; ``None`` when
    the families agree, the source or the env has none, or ``allow_family_mismatch`` is set.

    The presets that fit are those of the env's family whose actions are of the env's kind
    (``Discrete``, ``Box``); where none is (the CartPole presets, made for ``Discrete``
    actions, on Pendulum-v1's ``Box`` ones), those of other families whose actions are, with
    the override that runs one of them there.
    """
    family = chain_family(shipped)
    if family is None or cfg.allow_family_mismatch:
        return None
    env = env_family(cfg.env.id)
    if env is None or env == family:
        return None
    what = (f"config file {source} (built on {shipped[0]})" if is_config_file(source)
            else f"preset '{source}'")
    head = f"{what} is for {ENV_FAMILIES[family][1]}, but {cfg.env.id} is {ENV_FAMILIES[env][0]}"
    anyway = "to run it anyway, set allow_family_mismatch=true"
    own = family_presets(env)
    wanted = _action_kind(cfg.env.id, env)
    kinds = {name: _preset_action_kind(name) for name in own}
    fits = [name for name in own if wanted is None or kinds[name] == wanted]
    if fits or not own:
        return f"{head}; presets for {ENV_FAMILIES[env][1]}: {', '.join(fits) or 'none'}; {anyway}"
    made_for = " or ".join(sorted({str(kind) for kind in kinds.values()}))
    others: dict[str, list[str]] = {}
    for name in preset_names():
        other = source_family(name)
        if other is not None and other != env and _preset_action_kind(name) == wanted:
            others.setdefault(other, []).append(name)
    listed = ", ".join(f"{', '.join(names)} ({ENV_FAMILIES[other][1]})"
                       for other, names in others.items()) or "none"
    tail = anyway if family in others else (
        f"to run one of them on {cfg.env.id}, set allow_family_mismatch=true")
    return (f"{head} with {wanted} actions; the presets for {ENV_FAMILIES[env][1]} "
            f"({', '.join(own)}) are made for {made_for} actions; presets for {wanted} "
            f"actions: {listed}; {tail}")


_FAMILY_ACTIONS = {"atari": "Discrete", "minatar": "Discrete", "minigrid": "Discrete",
                   "mujoco": "Box"}
"""The kind of action space of every env of a family that has one kind (classic control has
``Discrete`` and ``Box`` envs)."""


def _action_kind(env_id: str, family: str | None) -> str | None:
    """The class name of ``env_id``'s action space (``Discrete``, ``Box``, ...): its family's
    (:data:`_FAMILY_ACTIONS`), else that of one env built to read it and closed; ``None`` when
    it cannot be built (the run itself then says why)."""
    if family in _FAMILY_ACTIONS:
        return _FAMILY_ACTIONS[family]
    import gymnasium as gym

    try:
        with warnings.catch_warnings():  # an out-of-date id's deprecation: the run warns
            warnings.simplefilter("ignore")
            env = gym.make(env_id)
    except Exception:
        return None
    try:
        return type(env.action_space).__name__
    finally:
        env.close()


def _preset_action_kind(name: str) -> str | None:
    """The kind of action space of the env a shipped preset is made for (its own ``env.id``)."""
    family = source_family(name)
    if family in _FAMILY_ACTIONS:
        return _FAMILY_ACTIONS[family]
    return _action_kind(resolve(name).env.id, family)


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    """Dotted keys nested: ``{"env.id": x}`` → ``{"env": {"id": x}}``."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def from_dict(data: dict[str, Any]) -> Config:
    """A :class:`Config` from :func:`to_dict`'s output (checkpoints, ``config.yaml``)."""
    return resolve(OmegaConf.create(data))


def resolved_content(name: str) -> str:
    """A source resolved over the schema alone, as canonical JSON (what a sweep plan pins)."""
    return json.dumps(to_dict(resolve(name)), sort_keys=True, ensure_ascii=False)
