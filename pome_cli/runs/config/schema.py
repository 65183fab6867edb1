"""The config's schema: one dataclass per group, each field's default and one-line doc.

:class:`Config` is everything ``pome run`` needs (``env``, ``ppo`` and ``pome`` groups beside
the run's own settings); each field is documented by the string below it, which
:func:`~pome_cli.runs.config.keys.field_docs` reads for ``pome presets show --docs``. The
derived sizes (``batch_size``, ``minibatch_size``, ``num_iterations``, ``planned_timesteps``)
are properties of :class:`Config`, never set, shown by :func:`derived_line` and
:func:`rounding_note`. A :class:`Config` is validated as it is built
(:func:`_validate`: the range checks, and the allowed values of the choice keys of
:mod:`pome_cli.runs.config.allowed`), so no invalid config exists.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from pome_cli.runs.config.allowed import _choice_problem, choices
from pome_cli.runs.errors import UserError

DERIVED_KEYS = ("batch_size", "minibatch_size", "num_iterations", "planned_timesteps")
"""Properties of :class:`Config`, computed from other keys; a config never sets them."""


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
    half_value_loss: bool = False
    """Halve L_v as ppo2 and CleanRL write it, 0.5·mean(...) before vf_coef (the paper's L_v
    has no ½; the MuJoCo presets set it: 0.25 in all with vf_coef 0.5)."""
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
    (c_T·(L_T per-cell mean + L_r), L_r reaching the hidden layer, so that the reward
    shapes the model's features; an ablation, off in every paper preset)."""
    critic_target: str = "paper"
    """What L_v regresses: 'paper' (Â + V, the advantage the policy gets) or 'model_free'
    (the GAE of the plain δ plus V: the critic kept clean of the bonus, which the policy's
    advantage keeps; an ablation, off in every paper preset)."""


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
    model_fit: str = "auto"
    """When the dynamics model trains on a rollout: 'inline' (in the rollout's last step,
    before the PPO update), 'background' (on a thread of its own, beside the PPO update and
    the next rollout, joined before the next rollout's bonuses: the same numbers), 'process'
    (the same in a worker process, for the MLP models, whose fit holds Python's GIL) or
    'auto'. On a CPU either pays only with a core beside torch's threads: 'auto' is
    'background' for the convolutional (grid, frame) models and 'process' for the MLP models
    there, and 'inline' elsewhere; a mode that would not pay runs inline with a one-line notice
    (docs/performance.md)."""
    allow_family_mismatch: bool = False
    """Run a preset on an env of another family than the one it is made for (its base's:
    Atari, MinAtar, MuJoCo or classic control), e.g. an Atari preset on HalfCheetah-v4; false:
    such a run is refused before anything is built, naming the presets that fit the env. A
    config with no such base, and an env of none of these families, are not checked."""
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


# ---------------------------------------------------------------------------- validation
def _validate(cfg: Config) -> None:
    """Raises :class:`UserError` (``invalid config: ...``) for the first check ``cfg`` fails."""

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


def _get(cfg: Config, key: str) -> Any:
    """The value of a dotted key of ``cfg``."""
    value: Any = cfg
    for part in key.split("."):
        value = getattr(value, part)
    return value
