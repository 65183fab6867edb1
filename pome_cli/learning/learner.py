"""The PPO learner: one implementation for every preset.

Each iteration collects ``num_steps`` steps from ``num_envs`` envs through
:class:`wrappers.PomeVectorWrapper`, reads the rollout's ``advantages`` and ``returns`` (POME,
plain GAE or model-based, as ``pome.target`` says) from ``info["pome"]``, and updates the
actor-critic on the PPO objective of the paper (eq. pome-obj)::

    L = −L^clip(θ) + β·KL[π_old || π_θ] − c_ent·H[π_θ] + c_v·L_v(φ)

with advantages normalised per minibatch (:func:`pome_cli.learning.ppo_loss.ppo_loss`), global
gradient clipping, and the learning rate (and, with ``ppo.clip_schedule: linear``, the clip
range) annealed linearly to 0. The dynamics model's own loss ``c_T·L_T + L_r`` is trained by
the wrapper on the same rollout, at the same (annealed) learning rate unless
``pome.model_lr`` sets one.
"""

from __future__ import annotations

import contextlib
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pome_cli import __version__
from pome_cli.envs.factory import make_envs
from pome_cli.learning.agents import ActorCritic, build_agent
from pome_cli.learning.ppo_loss import ppo_loss
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import save_checkpoint
from pome_cli.runs.config import Config
from pome_cli.runs.errors import UserError
from pome_cli.runs.run_logger import RunLogger
from wrappers import PomeVectorWrapper

__all__ = ["StopFlag", "TrainResult", "Trainer", "resolve_device"]


def resolve_device(name: str) -> torch.device:
    """``auto`` → CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError("device 'cuda' was asked for but no CUDA device is available")
    return torch.device(name)


def native_bf16(device: torch.device, cpu_flags: str | None = None) -> bool:
    """Whether ``device`` computes bf16 natively: a CUDA GPU that supports it, or a CPU with
    AMX or AVX-512 BF16 (elsewhere bf16 is emulated and slower than fp32)."""
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if cpu_flags is None:
        try:
            cpu_flags = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    return "amx_bf16" in cpu_flags or "avx512_bf16" in cpu_flags


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` → ``bf16`` where the hardware has native bf16, else ``fp32``."""
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


class StopFlag:
    """Set by SIGINT/SIGTERM while installed; the learner checks it between env steps."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __bool__(self) -> bool:
        return self.signum is not None

    def _handle(self, signum: int, frame: Any) -> None:
        self.signum = signum

    def install(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def uninstall(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


@dataclass
class TrainResult:
    """How a call of :meth:`Trainer.train` ended."""

    status: str
    """'finished', 'interrupted', or 'paused' (stopped after max_iterations)."""
    global_step: int
    iteration: int
    checkpoint: Path | None


def sample_actions(
    logits: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Categorical sampling by the Gumbel-max trick with an explicit generator."""
    u = torch.rand(logits.shape, generator=generator, device=logits.device)
    u = u.clamp_(min=torch.finfo(u.dtype).tiny)
    actions = torch.argmax(logits - torch.log(-torch.log(u)), dim=-1)
    logprobs = torch.log_softmax(logits, dim=-1).gather(1, actions[:, None]).squeeze(1)
    return actions, logprobs


def _mean_or_nan(values: list[float] | list[int]) -> float:
    return float(np.mean(values)) if values else float("nan")


def explained_variance(y_pred: np.ndarray, y_true: np.ndarray) -> float:
    """``1 − Var[y − ŷ] / Var[y]`` (NaN when ``Var[y] = 0``)."""
    var_y = float(np.var(y_true))
    return float("nan") if var_y == 0 else 1.0 - float(np.var(y_true - y_pred)) / var_y


class Trainer:
    """Builds the envs, the agent and the wrapper for a config, and trains them."""

    def __init__(self, cfg: Config, *, device: torch.device | None = None) -> None:
        self.cfg = cfg
        self.device = device if device is not None else resolve_device(cfg.device)
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        self.raw_envs, self.spec = make_envs(cfg.env)
        single_obs = self.raw_envs.single_observation_space
        single_act = self.raw_envs.single_action_space
        # The agent and the wrapper's default model refuse spaces they cannot handle.
        try:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(cfg.seed)
                agent = build_agent(single_obs, single_act)
            self.agent: ActorCritic = agent.to(self.device)
            if cfg.channels_last and len(single_obs.shape) == 3:
                self.agent.use_channels_last()
            self.precision = resolve_precision(cfg.precision, self.device)
            self.autocast_dtype = torch.bfloat16 if self.precision == "bf16" else None
            self.optimizer = torch.optim.Adam(
                self.agent.parameters(), lr=cfg.ppo.learning_rate, eps=cfg.ppo.adam_eps
            )
            self.envs = self._wrap(cfg)
        except ValueError as exc:
            self.raw_envs.close()
            raise UserError(f"{self.spec.display}: {exc}") from None
        model = self.envs.dynamics_model
        if cfg.channels_last and len(single_obs.shape) == 3 and hasattr(model, "use_channels_last"):
            model.use_channels_last()  # type: ignore[union-attr]
        self.action_generator = torch.Generator(device=self.device)
        self.action_generator.manual_seed(cfg.seed)
        self.minibatch_generator = torch.Generator()
        self.minibatch_generator.manual_seed(cfg.seed + 1)
        self.global_step = 0
        self.iteration = 0

    def _wrap(self, cfg: Config) -> PomeVectorWrapper:
        """The POME wrapper over the raw envs, as the config says."""
        pome = cfg.pome
        return PomeVectorWrapper(
            self.raw_envs,
            self.value_fn,
            num_steps=cfg.ppo.num_steps,
            gamma=cfg.ppo.gamma,
            gae_lambda=cfg.ppo.gae_lambda,
            alpha=pome.alpha,
            target=pome.target,
            model_lr=pome.model_lr if pome.model_lr is not None else cfg.ppo.learning_rate,
            model_epochs=pome.model_epochs,
            model_minibatches=pome.model_minibatches,
            model_loss_coef=pome.model_loss_coef,
            model_max_grad_norm=cfg.ppo.max_grad_norm,
            frame_prediction=pome.frame_prediction,
            device=self.device,
            seed=cfg.seed + 2,
            autocast_dtype=self.autocast_dtype,
        )

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        """bf16 autocast when the precision is bf16, else nothing."""
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.autocast_dtype)

    def value_fn(self, obs: torch.Tensor) -> torch.Tensor:
        """The critic ``V(s)`` the wrapper evaluates (float32 values)."""
        with self.autocast():
            return self.agent.get_value(obs).float()

    # ----------------------------------------------------------------------- summary
    def summary(self) -> str:
        """One line: env, observation shape, actions, parameters."""
        obs = self.raw_envs.single_observation_space
        act = self.raw_envs.single_action_space
        model = self.envs.dynamics_model
        model_params = 0 if model is None else sum(p.numel() for p in model.parameters())
        agent_params = sum(p.numel() for p in self.agent.parameters())
        return (
            f"env {self.spec.display} ({self.spec.family}, {self.cfg.env.num_envs} envs) | "
            f"obs {tuple(obs.shape)} {obs.dtype} | actions {act.n} | "
            f"agent {agent_params:,} params | dynamics model {model_params:,} params | "
            f"target {self.cfg.pome.target} | device {self.device} {self.precision}"
        )

    # ------------------------------------------------------------------ checkpointing
    def _rng_state(self) -> dict[str, Any]:
        return {
            "action": self.action_generator.get_state(),
            "minibatch": self.minibatch_generator.get_state(),
        }

    def state_dict(self, rng: dict[str, Any] | None = None) -> dict[str, Any]:
        """Everything a checkpoint holds at an iteration boundary."""
        return {
            "config": config_mod.to_dict(self.cfg),
            "agent": self.agent.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "wrapper": self.envs.state_dict(),
            "global_step": self.global_step,
            "iteration": self.iteration,
            "rng": rng if rng is not None else self._rng_state(),
            "env": self.spec.__dict__,
            "pome_version": __version__,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores a checkpoint's agent, optimizers, wrapper state, counters and RNGs."""
        self.agent.load_state_dict(state["agent"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.envs.load_state_dict(state["wrapper"])
        self.global_step = int(state["global_step"])
        self.iteration = int(state["iteration"])
        rng = state.get("rng", {})
        if "action" in rng:
            self.action_generator.set_state(rng["action"])
        if "minibatch" in rng:
            self.minibatch_generator.set_state(rng["minibatch"])

    # ------------------------------------------------------------------- schedules
    def schedule_fraction(self, iteration: int) -> float:
        """``f = 1 − (iteration − 1) / num_iterations``: 1 at the first iteration, → 0."""
        return 1.0 - (iteration - 1.0) / self.cfg.num_iterations

    def learning_rate(self, iteration: int) -> float:
        ppo = self.cfg.ppo
        return ppo.learning_rate * (self.schedule_fraction(iteration) if ppo.anneal_lr else 1.0)

    def clip_coef(self, iteration: int) -> float:
        """The clip range of ``iteration``: ``ε·f`` under the linear schedule (ppo2), else ``ε``."""
        ppo = self.cfg.ppo
        if ppo.clip_schedule == "linear":
            return ppo.clip_coef * self.schedule_fraction(iteration)
        return ppo.clip_coef

    def alpha(self, iteration: int) -> float:
        pome = self.cfg.pome
        if pome.alpha_schedule == "linear":
            return pome.alpha * self.schedule_fraction(iteration)
        return pome.alpha

    def model_lr(self, iteration: int) -> float:
        pome = self.cfg.pome
        if pome.model_lr is not None:
            return pome.model_lr
        return self.learning_rate(iteration)

    # ----------------------------------------------------------------------- training
    def train(
        self,
        run_dir: Path,
        logger: RunLogger,
        *,
        stop: StopFlag | None = None,
        on_iteration: Callable[[dict[str, Any]], None] | None = None,
        on_episode: Callable[[int, float, int], None] | None = None,
        max_iterations: int | None = None,
    ) -> TrainResult:
        """Trains until ``num_iterations`` (or ``max_iterations`` more), or until stopped.

        Writes ``checkpoints/latest.pt`` every ``checkpoint_every`` iterations and when
        stopped, and ``checkpoints/final.pt`` at the end.
        """
        cfg, dev = self.cfg, self.device
        ckpt_dir = Path(run_dir) / "checkpoints"
        num_steps, num_envs = cfg.ppo.num_steps, cfg.env.num_envs
        obs_space = self.raw_envs.single_observation_space
        obs_buf = torch.zeros((num_steps, num_envs, *obs_space.shape),
                              dtype=torch.from_numpy(np.zeros(0, obs_space.dtype)).dtype,
                              device=dev)
        actions_buf = torch.zeros((num_steps, num_envs), dtype=torch.long, device=dev)
        logprobs_buf = torch.zeros((num_steps, num_envs), device=dev)
        logits_buf = torch.zeros(
            (num_steps, num_envs, int(self.raw_envs.single_action_space.n)), device=dev
        )
        recent: deque[float] = deque(maxlen=100)

        start_iteration = self.iteration + 1
        end_iteration = cfg.num_iterations
        if max_iterations is not None:
            end_iteration = min(end_iteration, self.iteration + max_iterations)
        env_seed = cfg.seed if self.iteration == 0 else cfg.seed + 7919 * self.iteration
        next_obs, _ = self.envs.reset(seed=env_seed)
        start_time, start_step = time.perf_counter(), self.global_step

        for iteration in range(start_iteration, end_iteration + 1):
            rng_at_start = self._rng_state()
            lr = self.learning_rate(iteration)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            self.envs.model_lr = self.model_lr(iteration)
            self.envs.alpha = self.alpha(iteration)

            t_rollout = time.perf_counter()
            iter_scores: list[float] = []
            iter_lengths: list[int] = []
            info: dict[str, Any] = {}
            policy_s = env_s = 0.0
            for step in range(num_steps):
                t0 = time.perf_counter()
                obs_t = torch.from_numpy(next_obs).to(dev, non_blocking=True)
                obs_buf[step] = obs_t
                with torch.inference_mode(), self.autocast():
                    logits, value = self.agent(obs_t)
                    logits = logits.float()
                    action, logprob = sample_actions(logits, self.action_generator)
                actions_buf[step] = action
                logprobs_buf[step] = logprob
                logits_buf[step] = logits
                self.envs.provide_values(value)
                actions_np = action.cpu().numpy()
                t1 = time.perf_counter()
                next_obs, _, _, _, info = self.envs.step(actions_np)
                t2 = time.perf_counter()
                policy_s += t1 - t0
                env_s += t2 - t1 - self.envs.last_step_wrapper_time_s
                if "_episode" in info:
                    step_now = self.global_step + (step + 1) * num_envs
                    for i in np.flatnonzero(info["_episode"]):
                        score = float(info["episode"]["r"][i])
                        length = int(info["episode"]["l"][i])
                        iter_scores.append(score)
                        iter_lengths.append(length)
                        recent.append(score)
                        logger.log_episode(step_now, score, length)
                        if on_episode is not None:
                            on_episode(step_now, score, length)
                # A signal during the rollout drops it; one that lands during its last step
                # (where the wrapper trains its model on the rollout) lets the iteration
                # finish, so that the checkpoint holds the state of one iteration boundary.
                if stop and step < num_steps - 1:
                    return self._interrupt(ckpt_dir, rng_at_start)
            rollout_s = time.perf_counter() - t_rollout
            self.global_step += num_steps * num_envs
            rollout = info[self.envs.info_key]

            t_update = time.perf_counter()
            clip_coef = self.clip_coef(iteration)
            stats = self._update(
                obs_buf, actions_buf, logprobs_buf, logits_buf, rollout, clip_coef
            )
            update_s = time.perf_counter() - t_update
            self.iteration = iteration

            valid = rollout["valid"]
            sps = (self.global_step - start_step) / max(time.perf_counter() - start_time, 1e-9)
            metrics = {
                "global_step": self.global_step,
                "iteration": iteration,
                "charts/SPS": sps,
                "charts/learning_rate": lr,
                "charts/clip_coef": clip_coef,
                "charts/episodic_return": _mean_or_nan(iter_scores),
                "charts/episodic_length": _mean_or_nan(iter_lengths),
                **stats,
                "pome/bonus_mean": float(rollout["bonuses"][valid].mean()),
                "pome/bonus_abs_mean": float(np.abs(rollout["bonuses"][valid]).mean()),
                "pome/discrepancy_median": rollout["discrepancy_median"],
                "pome/alpha": rollout["alpha"] if cfg.pome.target == "pome" else float("nan"),
                "pome/model_loss": rollout["model_loss"],
                "pome/reward_model_loss": rollout["reward_model_loss"],
                "pome/model_train_loss": rollout["model_train_loss"],
                "time/rollout_s": rollout_s,
                "time/env_s": env_s,
                "time/policy_s": policy_s,
                "time/advantages_s": rollout["advantage_time_s"],
                "time/model_train_s": rollout["model_train_time_s"],
                "time/update_s": update_s,
                "recent_score": float(np.mean(recent)) if recent else float("nan"),
            }
            logger.log_iteration(metrics)
            if on_iteration is not None:
                on_iteration(metrics)
            if iteration % cfg.checkpoint_every == 0 and iteration < cfg.num_iterations:
                save_checkpoint(ckpt_dir / "latest.pt", self.state_dict())
            if stop:
                return self._interrupt(ckpt_dir, None)

        if self.iteration >= cfg.num_iterations:
            state = self.state_dict()
            save_checkpoint(ckpt_dir / "latest.pt", state)
            save_checkpoint(ckpt_dir / "final.pt", state)
            return TrainResult("finished", self.global_step, self.iteration, ckpt_dir / "final.pt")
        save_checkpoint(ckpt_dir / "latest.pt", self.state_dict())
        return TrainResult("paused", self.global_step, self.iteration, ckpt_dir / "latest.pt")

    def _interrupt(self, ckpt_dir: Path, rng: dict[str, Any] | None) -> TrainResult:
        """Saves the state of the last completed iteration (a partial rollout is dropped)."""
        path = ckpt_dir / "latest.pt"
        save_checkpoint(path, self.state_dict(rng))
        return TrainResult("interrupted", self.global_step, self.iteration, path)

    def _update(
        self,
        obs_buf: torch.Tensor,
        actions_buf: torch.Tensor,
        logprobs_buf: torch.Tensor,
        logits_buf: torch.Tensor,
        rollout: dict[str, Any],
        clip_coef: float,
    ) -> dict[str, float]:
        """The PPO update over one rollout, with the clip range ``clip_coef``."""
        cfg, ppo, dev = self.cfg, self.cfg.ppo, self.device
        batch = cfg.batch_size
        b_obs = obs_buf.reshape(batch, *obs_buf.shape[2:])
        b_actions = actions_buf.reshape(batch)
        b_logprobs = logprobs_buf.reshape(batch)
        b_old_logp_all = torch.log_softmax(logits_buf.reshape(batch, -1), dim=-1)
        b_advantages = torch.from_numpy(rollout["advantages"]).to(dev).reshape(batch)
        b_returns = torch.from_numpy(rollout["returns"]).to(dev).reshape(batch)
        b_values = torch.from_numpy(rollout["values"]).to(dev).reshape(batch)
        b_valid = torch.from_numpy(rollout["valid"]).to(dev).reshape(batch).float()

        clipfracs: list[torch.Tensor] = []
        approx_kl = torch.zeros((), device=dev)
        for _epoch in range(ppo.update_epochs):
            order = torch.randperm(batch, generator=self.minibatch_generator).to(dev)
            for mb_inds in order.split(cfg.minibatch_size):
                with self.autocast():
                    logits, newvalue = self.agent(b_obs[mb_inds])
                terms = ppo_loss(
                    logits,
                    newvalue,
                    b_actions[mb_inds],
                    b_logprobs[mb_inds],
                    b_old_logp_all[mb_inds],
                    b_advantages[mb_inds],
                    b_returns[mb_inds],
                    b_values[mb_inds],
                    b_valid[mb_inds],
                    clip_coef=clip_coef,
                    vf_coef=ppo.vf_coef,
                    ent_coef=ppo.ent_coef,
                    kl_coef=ppo.kl_coef,
                    norm_adv=ppo.norm_adv,
                    clip_vloss=ppo.clip_vloss,
                )
                self.optimizer.zero_grad(set_to_none=True)
                terms.loss.backward()
                nn.utils.clip_grad_norm_(self.agent.parameters(), ppo.max_grad_norm)
                self.optimizer.step()
                clipfracs.append(terms.clipfrac)
                approx_kl = terms.approx_kl
            if ppo.target_kl is not None and float(approx_kl) > ppo.target_kl:
                break

        valid = rollout["valid"].reshape(-1)
        y_pred = rollout["values"].reshape(-1)[valid]
        y_true = rollout["returns"].reshape(-1)[valid]
        return {
            "losses/value_loss": float(terms.value_loss.detach()),
            "losses/policy_loss": float(terms.policy_loss.detach()),
            "losses/entropy": float(terms.entropy.detach()),
            "losses/old_approx_kl": float(terms.old_approx_kl),
            "losses/approx_kl": float(terms.approx_kl),
            "losses/clipfrac": float(torch.stack(clipfracs).mean()),
            "losses/explained_variance": explained_variance(y_pred, y_true),
            "losses/kl_penalty": float(terms.kl.detach()),
        }

    def close(self) -> None:
        self.envs.close()
