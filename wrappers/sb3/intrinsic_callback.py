"""The SB3 callback for the reward-level bonuses: RND's or ICM's advantage added to an
unmodified SB3 PPO's rollout buffer, with an intrinsic critic of the callback's own."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from torch import nn

from wrappers.intrinsic.bonus_trainer import BonusTrainer, ICMLoss, RNDLoss
from wrappers.intrinsic.core import bonus_batch, compute_icm, compute_rnd, merge_observations
from wrappers.intrinsic.encoders import observation_kind
from wrappers.intrinsic.icm import ICMNetworks
from wrappers.intrinsic.result import IntrinsicResult
from wrappers.intrinsic.returns import combined_advantages
from wrappers.intrinsic.rnd import RNDNetworks
from wrappers.intrinsic.running_stats import DiscountedReturnFilter, RunningMeanStd
from wrappers.model_trainer import shuffle_generator
from wrappers.pome_data import Rollout
from wrappers.recorder import RolloutRecorder
from wrappers.sb3 import support
from wrappers.sb3.callback import PomeCallback
from wrappers.sb3.intrinsic_critic import IntrinsicCritic
from wrappers.validation import (
    check_choice,
    check_int,
    check_non_negative,
    check_optional_positive,
    check_positive,
    check_unit_interval,
)

__all__ = ["BONUSES", "IntrinsicBonusCallback"]

BONUSES = ("rnd", "icm")
"""The reward-level bonuses: Random Network Distillation, the Intrinsic Curiosity Module."""


class IntrinsicBonusCallback(BaseCallback):
    """Adds a reward-level bonus's advantage to the advantages of SB3's rollout buffer.

    Per rollout of ``k = n_steps`` steps of ``n = n_envs`` envs, after SB3 has computed its own
    GAE (``collect_rollouts`` calls ``compute_returns_and_advantage`` before
    ``on_rollout_end``):

    * the bonus's raw reward on each transition, with its networks as they were before the
      rollout (:func:`wrappers.intrinsic.compute_rnd` / :func:`~wrappers.intrinsic.compute_icm`
      on the recorded :class:`wrappers.Rollout`: the true next observations, episode ends),
      divided by the running std of its per-env discounted sum;
    * ``Â^int``, the non-episodic GAE (``int_gamma``, ``gae_lambda``) over the TD errors of the
      callback's own intrinsic critic ``V_int``
      (:class:`~wrappers.sb3.intrinsic_critic.IntrinsicCritic`);
    * ``rollout_buffer.advantages ← ext_coef · Â^ext + int_coef · Â^int``, ``Â^ext`` the
      buffer's advantages as they are (SB3's GAE, or POME's when a :class:`PomeCallback` comes
      before this callback in a ``CallbackList``). ``rollout_buffer.returns`` stays the
      extrinsic one, so SB3's value head keeps learning the extrinsic return. With
      ``int_coef = 0`` and ``ext_coef = 1`` the buffer is left as SB3 computed it, bit for bit.

    Then RND's observation statistics merge the rollout's next observations, the bonus's
    networks are fitted on the rollout (:class:`wrappers.intrinsic.BonusTrainer`) and the
    intrinsic critic on its returns ``R^int = Â^int + V_int(s_t)`` with the unclipped
    ``½ mean (V_int − R^int)²``.

    Combined with POME: ``CallbackList([PomeCallback(...), IntrinsicBonusCallback(...)])``;
    POME rewrites the extrinsic advantages first and this callback weighs them. The other
    order is refused (``ValueError`` at the first step of ``learn``).

    ``V_int``, RND's networks and ICM's see the observations SB3 stores (``VecNormalize``'s
    normalised ones where it normalises them), as floats; a channels-first image frame stack has
    no encoder here.

    Example (CartPole, 2 envs, RND):

        >>> from stable_baselines3 import PPO
        >>> from stable_baselines3.common.env_util import make_vec_env
        >>> from wrappers.sb3 import IntrinsicBonusCallback
        >>> env = make_vec_env("CartPole-v1", n_envs=2, seed=0)
        >>> model = PPO("MlpPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=0)
        >>> rnd = IntrinsicBonusCallback("rnd", int_coef=1.0, ext_coef=2.0, seed=0)
        >>> model = model.learn(128, callback=rnd)
        >>> rnd.last_result.intrinsic_advantages.shape, rnd.rollouts
        (torch.Size([32, 2]), 2)

    Args:
        bonus: one of :data:`BONUSES`.
        int_coef: ``c_int >= 0``, the intrinsic advantage's weight (CleanRL's 1).
        ext_coef: ``c_ext >= 0``, the extrinsic advantage's weight (CleanRL's 2).
        int_gamma: ``γ_int`` of the intrinsic return and of the normalising discounted sum.
        gae_lambda: ``λ`` of the intrinsic advantages; ``None``: the algorithm's.
        lr: the bonus networks' learning rate.
        epochs: passes over each rollout when fitting the bonus networks (0 freezes them).
        minibatches: minibatches per pass.
        max_grad_norm: clip the bonus networks' gradient norm to this, or ``None``.
        critic_lr: the intrinsic critic's learning rate.
        critic_epochs: passes over each rollout when fitting the critic (0 freezes it).
        critic_minibatches: minibatches per pass.
        feature_dim: the bonus networks' output width; ``None``: RND's 512, ICM's 64.
        update_proportion: RND: the share of each minibatch that trains the predictor.
        obs_rms: RND: the predictor input's statistics to start from (e.g.
            :func:`wrappers.intrinsic.random_agent_obs_stats`'s); ``None``: mean 0, variance 1.
        eta: ICM: ``η > 0``, the raw bonus's scale.
        beta: ICM: ``β`` in [0, 1], the forward loss's weight.
        seed: seeds the networks' and the critic's weights and the fits' shuffling; ``None``
            takes the algorithm's ``seed``. The networks are built under a forked torch RNG, so
            building them leaves SB3's random stream as it was.
        verbose: SB3's verbosity.

    Logged each rollout: ``intrinsic/<name>`` for each of
    :meth:`~wrappers.intrinsic.IntrinsicResult.diagnostics` and ``intrinsic/critic_loss``.

    Attributes:
        last_result: the latest rollout's :class:`wrappers.intrinsic.IntrinsicResult`.
        last_rollout: the :class:`wrappers.Rollout` it was computed from.
        last_extrinsic_advantages: ``Â^ext`` ``(k, n)`` as the buffer held it.
        rollouts: how many rollouts this callback has rewritten.
        networks, trainer, critic, obs_rms (RND), returns_filter, returns_rms: the bonus's
            state (``None`` before ``learn``).

    Raises (at construction): ``ValueError``/``TypeError`` for arguments out of range (a
    negative coefficient, an unknown bonus). Raises (when ``learn`` starts):
    :class:`wrappers.intrinsic.UnsupportedObservationSpace` for an observation space with no
    encoder, ``ValueError`` for ICM without ``Discrete`` actions, and ``TypeError`` for an
    algorithm, policy or buffer :class:`PomeCallback` does not support either.
    """

    def __init__(
        self,
        bonus: str = "rnd",
        int_coef: float = 1.0,
        ext_coef: float = 2.0,
        *,
        int_gamma: float = 0.99,
        gae_lambda: float | None = None,
        lr: float = 1e-3,
        epochs: int = 4,
        minibatches: int = 4,
        max_grad_norm: float | None = 0.5,
        critic_lr: float = 1e-3,
        critic_epochs: int = 4,
        critic_minibatches: int = 4,
        feature_dim: int | None = None,
        update_proportion: float = 0.25,
        obs_rms: RunningMeanStd | None = None,
        eta: float = 1.0,
        beta: float = 0.2,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        self.bonus = check_choice("bonus", bonus, BONUSES)
        self.int_coef = check_non_negative("int_coef", int_coef)
        self.ext_coef = check_non_negative("ext_coef", ext_coef)
        self.int_gamma = check_unit_interval("int_gamma", int_gamma)
        self.gae_lambda = None if gae_lambda is None else check_unit_interval(
            "gae_lambda", gae_lambda)
        self._trainer_settings = {
            "lr": check_positive("lr", lr), "epochs": check_int("epochs", epochs, minimum=0),
            "minibatches": check_int("minibatches", minibatches),
            "max_grad_norm": check_optional_positive("max_grad_norm", max_grad_norm)}
        self._critic_settings = {
            "lr": check_positive("critic_lr", critic_lr),
            "epochs": check_int("critic_epochs", critic_epochs, minimum=0),
            "minibatches": check_int("critic_minibatches", critic_minibatches)}
        self.feature_dim = (None if feature_dim is None
                            else check_int("feature_dim", feature_dim))
        update_proportion = check_unit_interval("update_proportion", update_proportion)
        self.update_proportion = check_positive("update_proportion", update_proportion)
        self.obs_rms = obs_rms
        self.eta = check_positive("eta", eta)
        self.beta = check_unit_interval("beta", beta)
        self.seed = seed
        self.networks: nn.Module | None = None
        self.trainer: BonusTrainer | None = None
        self.critic: IntrinsicCritic | None = None
        self.returns_filter: DiscountedReturnFilter | None = None
        self.returns_rms: RunningMeanStd | None = None
        self.last_result: IntrinsicResult | None = None
        self.last_rollout: Rollout | None = None
        self.last_extrinsic_advantages: np.ndarray | None = None
        self.rollouts = 0
        self._recorder: RolloutRecorder | None = None
        self._order_checked = False

    # ----------------------------------------------------------------- SB3 callback hooks
    def _init_callback(self) -> None:
        """Checks the algorithm and the spaces; builds the bonus and the critic once."""
        algo = self.model
        try:
            support.check_supported(algo)
        except TypeError as exc:  # its messages name PomeCallback, whose support this shares
            raise TypeError(str(exc).replace("PomeCallback", type(self).__name__)) from None
        observation_kind(algo.observation_space)
        self._order_checked = False
        if self.networks is None:
            self._build(algo.observation_space, algo.action_space, algo.n_envs)
        assert self.networks is not None and self.critic is not None
        self.networks.to(algo.device)
        self.critic.to(algo.device)

    def _on_rollout_start(self) -> None:
        algo = self.model
        space = algo.observation_space
        self._recorder = RolloutRecorder(algo.n_steps, algo.n_envs, space.shape, space.dtype)
        self._recorder.start(algo._last_obs)

    def _on_step(self) -> bool:
        """Records step ``t`` (as :class:`PomeCallback` does)."""
        if not self._order_checked:
            self._check_order(self.locals.get("callback"))
            self._order_checked = True
        assert self._recorder is not None
        self._recorder.record(**support.step_record(self.locals))
        return True

    def _on_rollout_end(self) -> None:
        """Writes ``ext_coef · Â^ext + int_coef · Â^int`` into the buffer's advantages, then fits
        the bonus's networks and the intrinsic critic on the rollout."""
        algo = self.model
        buffer = algo.rollout_buffer
        recorder = self._recorder
        assert recorder is not None and self.critic is not None
        if not recorder.full:
            raise RuntimeError(f"IntrinsicBonusCallback recorded {recorder.t} of the rollout's "
                               f"{recorder.num_steps} steps")
        rollout = support.buffer_rollout(recorder, buffer, self.locals, algo.policy)
        result = self._compute(rollout, float(
            algo.gae_lambda if self.gae_lambda is None else self.gae_lambda))
        assert result.intrinsic_advantages is not None and result.intrinsic_returns is not None
        k, n = rollout.num_steps, rollout.num_envs
        extrinsic = np.asarray(buffer.advantages, dtype=np.float32).reshape(k, n)
        self.last_extrinsic_advantages = extrinsic.copy()
        combined = combined_advantages(
            torch.from_numpy(extrinsic.copy()),
            result.intrinsic_advantages.detach().to("cpu", torch.float32),
            self.ext_coef, self.int_coef)
        buffer.advantages = combined.numpy().reshape(buffer.advantages.shape).astype(np.float32)

        if self.bonus == "rnd":
            assert self.obs_rms is not None
            merge_observations(self.obs_rms, rollout)
        batch = bonus_batch(rollout)
        assert self.trainer is not None
        terms = self.trainer.fit(batch) if batch.obs.shape[0] > 0 else {}
        result.bonus_train_loss = terms.get("loss", float("nan"))
        mask = rollout.decisions.reshape(-1)
        critic_loss = self.critic.fit(rollout.obs.reshape(k * n, *rollout.obs.shape[2:])[mask],
                                      result.intrinsic_returns.reshape(-1)[mask])
        self.last_result, self.last_rollout = result, rollout
        self.rollouts += 1
        for name, value in result.diagnostics().items():
            self.logger.record(f"intrinsic/{name}", value)
        self.logger.record("intrinsic/critic_loss", critic_loss)
        self._recorder = None

    # ------------------------------------------------------------------------ internals
    def _compute(self, rollout: Rollout, gae_lambda: float) -> IntrinsicResult:
        """The bonus's core function on ``rollout`` with the intrinsic critic."""
        critic = self.critic
        assert critic is not None and self.returns_filter is not None
        assert self.returns_rms is not None
        options: dict[str, Any] = {"int_value_fn": critic, "int_gamma": self.int_gamma,
                                   "gae_lambda": gae_lambda}
        if self.bonus == "rnd":
            assert self.obs_rms is not None
            return compute_rnd(rollout, self.networks, self.obs_rms,  # type: ignore[arg-type]
                               self.returns_filter, self.returns_rms, **options)
        return compute_icm(rollout, self.networks, self.returns_filter,  # type: ignore[arg-type]
                           self.returns_rms, eta=self.eta, **options)

    def _build(self, obs_space: spaces.Space, action_space: spaces.Space, n_envs: int) -> None:
        seed = self.seed if self.seed is not None else getattr(self.model, "seed", None)
        init, fit = shuffle_generator(seed), shuffle_generator(None if seed is None else seed + 1)
        critic_init = shuffle_generator(None if seed is None else seed + 2)
        critic_fit = shuffle_generator(None if seed is None else seed + 3)
        shape = tuple(obs_space.shape or ())
        if self.obs_rms is not None and tuple(self.obs_rms.mean.shape) != shape:
            raise ValueError(f"obs_rms has shape {tuple(self.obs_rms.mean.shape)}, the "
                             f"observations {shape}")
        with torch.random.fork_rng(devices=[]):  # layer construction draws from torch's RNG
            if self.bonus == "rnd":
                networks: nn.Module = RNDNetworks(obs_space, init, self.feature_dim or 512)
                self.obs_rms = self.obs_rms if self.obs_rms is not None else RunningMeanStd(shape)
                loss: RNDLoss | ICMLoss = RNDLoss(
                    networks, self.obs_rms, self.update_proportion)  # type: ignore[arg-type]
            else:
                networks = ICMNetworks(obs_space, action_space, init, self.feature_dim or 64)
                loss = ICMLoss(networks, self.beta)  # type: ignore[arg-type]
            self.critic = IntrinsicCritic(obs_space, critic_init, critic_fit,
                                          **self._critic_settings)  # type: ignore[arg-type]
        self.networks = networks.to(self.model.device)
        self.trainer = BonusTrainer(loss, fit, **self._trainer_settings)  # type: ignore[arg-type]
        self.returns_filter = DiscountedReturnFilter(self.int_gamma, n_envs)
        self.returns_rms = RunningMeanStd()

    def _check_order(self, callback: Any) -> None:
        """Refuses a :class:`PomeCallback` after this one in ``learn``'s callbacks: it would
        overwrite the combined advantages."""
        order = list(_flatten(callback))
        if self not in order:
            return
        later = order[order.index(self) + 1:]
        if any(isinstance(cb, PomeCallback) for cb in later):
            raise ValueError(
                "PomeCallback comes after IntrinsicBonusCallback and would overwrite the combined "
                "advantages: pass CallbackList([PomeCallback(...), IntrinsicBonusCallback(...)])")


def _flatten(callback: Any) -> list[BaseCallback]:
    """The callbacks of a (nested) ``CallbackList`` in the order SB3 calls them."""
    if isinstance(callback, CallbackList):
        return [inner for cb in callback.callbacks for inner in _flatten(cb)]
    return [callback] if isinstance(callback, BaseCallback) else []
