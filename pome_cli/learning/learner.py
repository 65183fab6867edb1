"""The PPO learner, :class:`PPOTrainer`: one implementation for every preset.

Each iteration of :meth:`PPOTrainer.train` is the paper's Algorithm 1:

1. the iteration's learning rates and α (:mod:`~pome_cli.learning.schedules`);
2. a rollout of ``num_steps`` steps of ``num_envs`` envs through the env stack
   (:class:`~pome_cli.envs.stack.EnvStack`: raw envs → normalisation →
   :class:`wrappers.PomeVectorWrapper`), sampled from the policy (in torch, or in NumPy with
   ``host_rollout``). On its last step the wrapper computes the rollout's ``advantages`` and
   ``returns`` (POME, plain GAE or model-based, as ``pome.target`` says) and trains its
   dynamics model on it (``c_T·L_T + L_r``, at the agent's annealed learning rate unless
   ``pome.model_lr`` sets one); its results arrive in ``info["pome"]``;
3. the rollout ends in the env stack (normalisation statistics, games' state);
4. the PPO update of the actor-critic (:class:`~pome_cli.learning.ppo_update.PPOUpdate`);
5. the iteration's metrics, and a checkpoint every ``checkpoint_every`` iterations.

``model_fit`` (:func:`~pome_cli.runs.runtime.resolve_model_fit`) ``background`` or
``process``: the wrapper fits its model on a thread or in a process of its own from the end of
step 2 on, beside the update and the next rollout, and joins it where the next rollout's
bonuses need the model; the iteration's metrics row waits for it
(:class:`~pome_cli.learning.metrics_row.HeldRow`). The numbers are the inline path's.

Building a :class:`PPOTrainer` refuses spaces no agent takes (:class:`UserError`, one line)
before anything is built over the envs, closes the envs if it fails, and changes no
process-wide setting: the entry points set threads and signal handlers through
:mod:`pome_cli.runs.runtime`; every seed comes from :class:`pome_cli.runs.seeds.SeedPlan`.

Host synchronisation: an env step waits for the device once, for the download of its actions
(and values, in the same wait: :class:`~pome_cli.learning.transfer.StepTransfer`); the update
waits at most once per epoch and once at its end (:mod:`~pome_cli.learning.ppo_update`).

``compile`` (``default`` or ``reduce-overhead``) runs the rollout's policy forward and the
update's forward and loss through ``torch.compile`` (and the vector dynamics model's
training loss, with ``default``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.vector import VectorEnv

from pome_cli.envs.factory import make_envs
from pome_cli.envs.stack import EnvStack
from pome_cli.learning import checkpointing, schedules
from pome_cli.learning.agents import ActorCritic, build_agent, check_spaces
from pome_cli.learning.checkpointing import TrainResult
from pome_cli.learning.episodes import EpisodeStats
from pome_cli.learning.host_policy import HostGaussianPolicy
from pome_cli.learning.metrics_row import HeldRow, iteration_metrics
from pome_cli.learning.ppo_update import PPOUpdate, autocast, mark_cudagraph_step
from pome_cli.learning.rollout import HostViews, RolloutBuffers
from pome_cli.learning.timing import PhaseTimer, StepRate
from pome_cli.learning.transfer import StepTransfer
from pome_cli.runs.config import Config
from pome_cli.runs.errors import UserError
from pome_cli.runs.layout import RunLayout
from pome_cli.runs.metrics import IterationMetrics
from pome_cli.runs.run_logger import RunLogger
from pome_cli.runs.runtime import (
    StopFlag,
    cpu_cores,
    resolve_compile,
    resolve_device,
    resolve_model_fit,
    resolve_precision,
)
from pome_cli.runs.seeds import SeedPlan

__all__ = ["PPOTrainer", "TrainResult"]


class PPOTrainer:
    """Builds the env stack, the agent and its PPO update for a config, and trains them."""

    def __init__(self, cfg: Config, *, device: torch.device | None = None) -> None:
        self.cfg = cfg
        self.device = device if device is not None else resolve_device(cfg.device)
        self.compile_mode = resolve_compile(cfg.compile, self.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        self.autocast_dtype = torch.bfloat16 if self.precision == "bf16" else None
        self.seeds = SeedPlan(cfg.seed)
        raw_envs, self.spec = make_envs(cfg.env)
        self.obs_space = raw_envs.single_observation_space
        """One env's observations as the raw envs give them (the rollout buffer's dtype)."""
        self.action_space = raw_envs.single_action_space
        try:
            self._build(cfg, raw_envs)
        except BaseException:
            stack = getattr(self, "envs", None)  # it closes the raw envs beneath it
            (raw_envs if stack is None else stack).close()
            raise

    def _build(self, cfg: Config, raw_envs: VectorEnv) -> None:
        """Everything over the raw envs; :class:`UserError` first for spaces the agent, the
        normalisation or the wrapper's default model cannot handle."""
        try:
            check_spaces(self.obs_space, self.action_space, family=self.spec.family)
        except ValueError as exc:
            raise UserError(f"{self.spec.display}: {exc}") from None
        frames = len(self.obs_space.shape) == 3
        self.notices: list[str] = []
        """One-line notices for the user (a setting that does not apply here)."""
        self.model_fit = "inline"
        if cfg.pome.target != "model_free":  # else there is no model to fit
            self.model_fit, notice = resolve_model_fit(
                cfg.model_fit, self.device, threads=torch.get_num_threads(),
                cores=cpu_cores(), conv_model=frames,
            )
            self.notices += [] if notice is None else [notice]
        try:
            # The initial weights come from torch's CPU generator, seeded and then restored.
            with torch.random.fork_rng(devices=[]):
                torch.default_generator.manual_seed(self.seeds.agent_init_seed)
                agent = build_agent(self.obs_space, self.action_space, family=self.spec.family)
            self.agent: ActorCritic = agent.to(self.device)
            if cfg.channels_last and frames:
                self.agent.use_channels_last()
            self.envs = EnvStack(
                raw_envs, cfg, self.value_fn, device=self.device, seed=self.seeds.wrapper_seed,
                autocast_dtype=self.autocast_dtype,
                # Inductor without CUDA graphs: the model's losses are kept across minibatches.
                model_compile_mode="none" if self.compile_mode == "none" else "default",
                model_fit=self.model_fit,
            )
        except ValueError as exc:
            raise UserError(f"{self.spec.display}: {exc}") from None
        self.action_generator = torch.Generator(device=self.device)
        self.action_generator.manual_seed(self.seeds.action_generator_seed)
        self.minibatch_generator = torch.Generator()
        self.minibatch_generator.manual_seed(self.seeds.minibatch_generator_seed)
        self.global_step = 0
        self.iteration = 0
        # The frame layout of the agent's first convolution is also that of the rollout's
        # observation buffer (and so of every minibatch gathered from it).
        first = frames and not self.agent.channels_last_input
        self.obs_memory_format = self.agent.memory_format if first else torch.contiguous_format
        self.distribution = self.agent.distribution
        continuous = self.distribution.continuous
        self.action_shape: tuple[int, ...] = tuple(self.action_space.shape) if continuous else ()
        self.action_dtype = torch.float32 if continuous else torch.long
        self.action_bounds = (
            (self.action_space.low.astype(np.float32), self.action_space.high.astype(np.float32))
            if continuous else None
        )
        """A Box action space's bounds: the envs get the Gaussian's samples clipped to them."""
        self.transfer = StepTransfer(
            tuple(self.obs_space.shape), torch.from_numpy(np.zeros(0, self.obs_space.dtype)).dtype,
            cfg.env.num_envs, self.device,
            action_shape=self.action_shape, action_dtype=self.action_dtype,
        )
        self.ppo_update = PPOUpdate(
            self.agent, cfg, minibatch_generator=self.minibatch_generator, device=self.device,
            compile_mode=self.compile_mode, autocast_dtype=self.autocast_dtype,
            action_shape=self.action_shape,
        )
        self.optimizer = self.ppo_update.optimizer
        self.host_policy = (
            HostGaussianPolicy(self.agent)
            if cfg.host_rollout and HostGaussianPolicy.supports(self.agent, self.device)
            else None
        )
        """The rollout's policy step in NumPy (``host_rollout``), or ``None``: in torch."""
        self.policy: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]] = self.agent
        if self.compile_mode != "none":
            self.policy = torch.compile(self.agent, mode=self.compile_mode, dynamic=False)

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        """bf16 autocast when the precision is bf16, else nothing."""
        return autocast(self.device, self.autocast_dtype)

    def value_fn(self, obs: torch.Tensor) -> torch.Tensor:
        """The critic ``V(s)`` the wrapper evaluates (float32 values)."""
        with self.autocast():
            return self.agent.get_value(obs).float()

    # ----------------------------------------------------------------------- summary
    def summary(self) -> str:
        """One line: env, observation shape, actions, parameters."""
        obs = self.envs.pome.single_observation_space
        model = self.envs.pome.dynamics_model
        model_params = 0 if model is None else sum(p.numel() for p in model.parameters())
        agent_params = sum(p.numel() for p in self.agent.parameters())
        return (
            f"env {self.spec.display} ({self.spec.family}, {self.cfg.env.num_envs} envs) | "
            f"obs {tuple(obs.shape)} {obs.dtype} | actions {self._actions_text()} | "
            f"agent {agent_params:,} params | dynamics model {model_params:,} params"
            + ("" if self.envs.normalization is None else " | normalised "
               + " and ".join(name for name, on in (("obs", self.cfg.env.normalize_obs),
                                                    ("rewards", self.cfg.env.normalize_reward))
                              if on))
            + f" | target {self.cfg.pome.target} | device {self.device} {self.precision}"
            + ("" if self.compile_mode == "none" else f" | compile {self.compile_mode}")
            + ("" if self.host_policy is None else " | rollout policy in NumPy")
            + {"background": " | model fit in background",
               "process": " | model fit in its own process"}.get(self.model_fit, "")
        )

    def _actions_text(self) -> str:
        space = self.action_space
        if hasattr(space, "n"):
            return str(int(space.n))
        return f"Box{tuple(space.shape)} [{float(space.low.min()):g}, {float(space.high.max()):g}]"

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self, rng: dict[str, Any] | None = None) -> dict[str, Any]:
        """Everything a checkpoint holds at an iteration boundary
        (:func:`~pome_cli.learning.checkpointing.trainer_state`)."""
        return checkpointing.trainer_state(self, rng)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores a checkpoint's agent, optimizers, env stack, counters and RNGs."""
        checkpointing.load_trainer_state(self, state)

    def _apply_schedules(self, iteration: int) -> None:
        """Sets the annealed learning rates and α of ``iteration``."""
        for group in self.optimizer.param_groups:
            group["lr"] = schedules.learning_rate(self.cfg, iteration)
        self.envs.pome.model_lr = schedules.model_lr(self.cfg, iteration)
        self.envs.pome.alpha = schedules.alpha(self.cfg, iteration)

    # ----------------------------------------------------------------------- training
    def train(
        self,
        run_dir: Path,
        logger: RunLogger,
        *,
        stop: StopFlag | None = None,
        on_iteration: Callable[[IterationMetrics], None] | None = None,
        on_episode: Callable[..., None] | None = None,
        max_iterations: int | None = None,
        recent_scores: Sequence[float] = (),
    ) -> TrainResult:
        """Trains until ``num_iterations`` (or ``max_iterations`` more), or until stopped.

        Each iteration is the paper's Algorithm 1: collect a rollout, take its advantages
        from the wrapper, update the agent, log, checkpoint. Writes ``checkpoints/latest.pt``
        every ``checkpoint_every`` iterations and when stopped, and ``checkpoints/final.pt``
        at the end. ``recent_scores``: the scores the recent-score display starts from (a
        resumed run's last games, from its ``episodes.csv``). ``on_episode``: called for each
        game that ends as ``(global_step, score, length)``, with its ``success`` after them
        where the env reports it (MiniGrid).
        """
        layout = RunLayout(run_dir)
        buffers = self._new_buffers()
        sinks = [logger.log_episode] + ([on_episode] if on_episode is not None else [])
        episodes = EpisodeStats(sinks, recent=recent_scores)
        step_rate = StepRate(self.global_step)
        last_iteration = self.cfg.num_iterations
        if max_iterations is not None:
            last_iteration = min(last_iteration, self.iteration + max_iterations)
        next_obs = self.envs.start(self.seeds.env_reset_seed(self.iteration))

        def log(metrics: IterationMetrics) -> None:
            logger.log_iteration(metrics)
            if on_iteration is not None:
                on_iteration(metrics)

        held = HeldRow(self.envs.pome, self.model_fit, log)
        for iteration in range(self.iteration + 1, last_iteration + 1):
            rng_at_start = checkpointing.rng_state(self)
            self._apply_schedules(iteration)
            timer = PhaseTimer()
            episodes.new_iteration()
            with timer.phase("rollout"):
                collected = self._collect_rollout(next_obs, buffers, episodes, timer, stop)
            if collected is None:  # stopped during the rollout: it is dropped
                held.flush(join=True)
                return checkpointing.interrupt(self, layout, rng_at_start)
            held.flush(join=False)  # the rollout's end joined that fit
            next_obs, last_info = collected
            next_obs = self.envs.end_rollout(next_obs)
            self.global_step += self.cfg.batch_size
            pome_info = self.envs.pome_info(last_info)
            with timer.phase("update"):
                clip_coef = schedules.clip_coef(self.cfg, iteration)
                losses = self.ppo_update(buffers, pome_info, clip_coef)
            self.iteration = iteration
            held.hold(iteration_metrics(
                self.cfg, global_step=self.global_step, iteration=iteration, pome_info=pome_info,
                losses=losses, episodes=episodes, timer=timer, step_rate=step_rate,
                fit_wait_s=self.envs.pome.last_fit_wait_s), pome_info)
            if self.model_fit == "inline" or (
                stop or iteration == last_iteration or checkpointing.saves_now(self)
            ):
                held.flush(join=True)  # a checkpoint never runs ahead of metrics.csv
            checkpointing.save_on_cadence(self, layout)
            if stop:
                held.flush(join=True)  # the stop came after the row was held back
                return checkpointing.interrupt(self, layout, None)
        return checkpointing.finish(self, layout)

    # ------------------------------------------------------------------------ rollout
    def _new_buffers(self) -> RolloutBuffers:
        return RolloutBuffers.zeros(
            self.cfg.ppo.num_steps, self.cfg.env.num_envs, self.obs_space, self.policy_size,
            self.device, obs_memory_format=self.obs_memory_format,
            action_shape=self.action_shape, action_dtype=self.action_dtype,
        )

    @property
    def policy_size(self) -> int:
        """The length of the policy's parameter vector: ``A`` logits, or ``2D`` for a
        Gaussian over ``D`` action dimensions."""
        act = self.action_space
        return 2 * int(act.shape[0]) if self.distribution.continuous else int(act.n)

    def _collect_rollout(
        self,
        next_obs: np.ndarray,
        buffers: RolloutBuffers,
        episodes: EpisodeStats,
        timer: PhaseTimer,
        stop: StopFlag | None,
    ) -> tuple[np.ndarray, dict[str, Any]] | None:
        """Steps the envs ``num_steps`` times with the policy, filling ``buffers``.

        Returns the next observations and the info of the rollout's last step, or ``None``
        when ``stop`` is set before that step. A signal during the last step (where the
        wrapper trains its model on the rollout) lets the iteration finish, so that the
        checkpoint holds the state of one iteration boundary.
        """
        num_steps, num_envs = self.cfg.ppo.num_steps, self.cfg.env.num_envs
        wrapper = self.envs.pome
        info: dict[str, Any] = {}
        host = None
        if self.host_policy is not None:
            self.host_policy.refresh()
            host = HostViews.of(buffers)
        for step in range(num_steps):
            with timer.phase("policy"):
                actions = self._act(next_obs, step, buffers, host)
            with timer.phase("env"):
                next_obs, _, _, _, info = wrapper.step(actions)
            timer.subtract("env", wrapper.last_step_wrapper_time_s)
            episodes.record(info, self.global_step + (step + 1) * num_envs)
            if stop and step < num_steps - 1:
                return None
        return next_obs, info

    def _act(
        self, next_obs: np.ndarray, step: int, buffers: RolloutBuffers,
        host: HostViews | None = None,
    ) -> np.ndarray:
        """Samples the policy at ``next_obs`` into step ``step`` of ``buffers``, hands its
        values ``V(s)`` to the wrapper, and returns the actions for the envs: Gaussian samples
        clipped to the action bounds (the buffer keeps them as drawn, for the ratio; the
        wrapper records, and its dynamics model sees, the clipped action the env executes).
        ``host``: NumPy views of ``buffers`` for the NumPy policy step."""
        if host is not None:
            actions, values = self._sample_host(next_obs, step, host)
        else:
            actions, values = self._sample(next_obs, step, buffers)
        self.envs.pome.provide_values(values)
        if self.action_bounds is not None:
            actions = np.clip(actions, *self.action_bounds)
        return actions

    def _sample(
        self, next_obs: np.ndarray, step: int, buffers: RolloutBuffers
    ) -> tuple[np.ndarray, np.ndarray]:
        """The policy's actions and values ``V(s)`` at ``next_obs``, on the host; step ``step``
        of ``buffers`` filled.

        The observations are copied once, into the rollout buffer (in its layout), and the
        policy reads them there; actions and values come back to the host in one wait.
        """
        obs = self.transfer.upload(next_obs, buffers.obs[step])
        with torch.inference_mode(), self.autocast():
            mark_cudagraph_step(self.compile_mode)
            policy_params, value = self.policy(obs)
            policy_params = policy_params.float()
            action, logprob = self.distribution.sample(policy_params, self.action_generator)
        buffers.actions[step] = action
        buffers.logprobs[step] = logprob
        buffers.policy_params[step] = policy_params
        return self.transfer.download(action, value)

    def _sample_host(
        self, next_obs: np.ndarray, step: int, host: HostViews
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_sample` by :attr:`host_policy`: the same buffers filled (through their
        NumPy views), the same noise drawn from the same generator."""
        assert self.host_policy is not None
        host.obs[step] = next_obs
        shape = (self.cfg.env.num_envs, *self.action_shape)
        noise = torch.randn(shape, generator=self.action_generator).numpy()
        actions, logprobs, params, values = self.host_policy.step(host.obs[step], noise)
        host.actions[step] = actions
        host.logprobs[step] = logprobs
        host.policy_params[step] = params
        return actions, values

    def close(self) -> None:
        self.envs.close()
