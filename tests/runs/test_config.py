"""The config schema, presets and overrides (what the wheel ships: tests/project/test_wheel.py)."""

from __future__ import annotations

import re

import pytest

from pome_cli.runs import config as C
from pome_cli.runs.errors import UserError
from pome_cli.learning.learner import PPOTrainer
from pome_cli.runs import config as config_mod


def test_every_preset_resolves_and_has_a_description():
    names = C.preset_names()
    assert len(names) == 13
    for name in names:
        cfg = C.resolve(name)
        assert cfg.description
        assert cfg.batch_size == cfg.env.num_envs * cfg.ppo.num_steps


def test_paper_presets_share_everything_but_the_pome_settings():
    ppo = C.to_dict(C.resolve("atari-ppo"))
    for name in ("atari-decay", "atari-nondecay", "atari-model-based"):
        other = C.to_dict(C.resolve(name))
        for group in ("env", "ppo"):
            assert other[group] == ppo[group], (name, group)
    assert C.resolve("atari-decay").pome.alpha_schedule == "linear"
    assert C.resolve("atari-nondecay").pome.alpha_schedule == "constant"
    assert C.resolve("atari-model-based").pome.target == "model_based"
    assert C.resolve("atari-ppo").pome.target == "model_free"
    minatar_ppo, minatar_pome = (C.to_dict(C.resolve(n)) for n in ("minatar-ppo", "minatar-pome"))
    assert {k: v for k, v in minatar_ppo.items() if k not in ("pome", "description")} == {
        k: v for k, v in minatar_pome.items() if k not in ("pome", "description")}
    minatar_decay = C.to_dict(C.resolve("minatar-decay"))
    assert {**minatar_decay["pome"], "alpha_schedule": "constant"} == minatar_pome["pome"]
    assert minatar_decay["pome"]["alpha_schedule"] == "linear"
    assert {k: v for k, v in minatar_decay.items() if k not in ("pome", "description")} == {
        k: v for k, v in minatar_pome.items() if k not in ("pome", "description")}


def test_resolution_order_and_derived_sizes():
    cfg = C.resolve("atari-nondecay", ["ppo.num_steps=64", "env.num_envs=4"],
                    {"seed": 9, "env.id": "Pong", "ppo.num_steps": 32})
    assert cfg.seed == 9 and cfg.env.id == "Pong"
    assert cfg.ppo.num_steps == 64  # overrides win over options
    assert (cfg.batch_size, cfg.minibatch_size) == (256, 64)
    assert cfg.num_iterations == 10_000_000 // 256


def test_round_trip_through_a_dict():
    cfg = C.resolve("cartpole-pome", ["pome.alpha=0.05"])
    assert C.from_dict(C.to_dict(cfg)) == cfg


@pytest.mark.parametrize("override, message", [
    ("ppo.lerning_rate=1", "did you mean 'ppo.learning_rate'"),
    ("env=3", "is a group"),
    ("ppo.num_minibatches=3", "not divisible"),
    ("pome.target=bogus", "pome.target must be one of 'pome', 'model_free', 'model_based'"),
    ("pome.target=model-based", "(did you mean 'model_based'?)"),
    ("pome.alpha_schedule=linaer", "(did you mean 'linear'?)"),
    ("ppo.clip_schedule=cosine", "ppo.clip_schedule must be one of 'constant', 'linear'"),
    ("pome.frame_prediction=new", "(did you mean 'newest'?)"),
    ("env.vectorization=asnyc", "(did you mean 'async'"),
    ("ppo.total_timesteps=10", "less than one rollout"),
    ("device=tpu", "device must be one of 'auto', 'cpu', 'cuda' (or 'cuda:N')"),
])
def test_bad_overrides(override: str, message: str):
    with pytest.raises(UserError, match=re.escape(message)):
        C.resolve("cartpole-ppo", [override])


def test_cuda_devices_by_index_are_accepted():
    assert C.resolve("cartpole-ppo", ["device=cuda:1"]).device == "cuda:1"


def test_every_field_has_a_doc():
    docs = C.field_docs()
    assert set(C.config_keys()) == set(docs)
    assert all(doc.strip() for doc in docs.values())


def test_precision_auto_means_bf16_only_on_native_bf16_hardware():
    import torch

    from pome_cli.runs.runtime import native_bf16, resolve_precision

    cpu = torch.device("cpu")
    assert native_bf16(cpu, "flags : fpu sse avx512f amx_bf16 amx_tile")
    assert native_bf16(cpu, "flags : fpu sse avx512f avx512_bf16")
    assert not native_bf16(cpu, "flags : fpu sse avx2 avx512f")
    assert resolve_precision("fp32", cpu) == "fp32"
    assert resolve_precision("bf16", cpu) == "bf16"
    assert resolve_precision("auto", cpu) == ("bf16" if native_bf16(cpu) else "fp32")
    assert C.resolve("atari-ppo").precision == "fp32"  # until bf16 is shown harmless on Atari
    assert C.resolve("cartpole-ppo").precision == "fp32"
    with pytest.raises(UserError, match="precision must be"):
        C.resolve("cartpole-ppo", ["precision=fp16"])


# ------------------------------------------------------------ the model's gradient clip
@pytest.mark.parametrize(("agent_clip", "model_clip"), [("0.5", "3.0"), ("9.0", "null")])
def test_the_model_clip_is_its_own_field(agent_clip: str, model_clip: str) -> None:
    cfg = config_mod.resolve("cartpole-pome", [f"ppo.max_grad_norm={agent_clip}",
                                               f"pome.model_max_grad_norm={model_clip}"])
    trainer = PPOTrainer(cfg)
    try:
        assert trainer.envs.pome.trainer is not None
        expected = None if model_clip == "null" else float(model_clip)
        assert trainer.envs.pome.model_max_grad_norm == expected
        assert trainer.envs.pome.trainer.max_grad_norm == expected
    finally:
        trainer.close()


def test_a_bad_model_clip_is_one_line() -> None:
    with pytest.raises(UserError, match=r"pome.model_max_grad_norm must be > 0 or null"):
        config_mod.resolve("cartpole-pome", ["pome.model_max_grad_norm=0"])


# ---------------------------------------------------------------- step budget rounding
def test_a_whole_budget_says_nothing() -> None:
    cfg = config_mod.resolve("cartpole-ppo", ["ppo.total_timesteps=1024"])
    assert config_mod.rounding_note(cfg) is None
    assert cfg.planned_timesteps == 1024
