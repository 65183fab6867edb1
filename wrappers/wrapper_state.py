"""What :class:`wrappers.PomeVectorWrapper` keeps between rollouts, and its checkpoint.

:class:`WrapperState` is the wrapper's base class that owns the dynamics model, its
:class:`~wrappers.model_trainer.DynamicsModelTrainer`, the settings a learner may change
between rollouts (``alpha``, ``model_lr`` and the model's training settings, read from and
written to the trainer) and their :meth:`~WrapperState.state_dict`. Its other base,
:class:`~wrappers.recording_wrapper.RecordingVectorWrapper`, records the rollouts; the wrapper
itself computes the advantages.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from wrappers.background_fit import ModelFit
from wrappers.deferred_fit import DeferredFit
from wrappers.model_trainer import DynamicsModelTrainer, shuffle_generator
from wrappers.pome_data import Rollout
from wrappers.validation import (
    check_autocast_dtype,
    check_int,
    check_module,
    check_non_negative,
    check_optional_positive,
)

__all__ = ["WrapperState"]


class _TrainerSetting:
    """An attribute that lives on the trainer, or on the object when it has none."""

    def __init__(self, trainer_attr: str, check: Callable[[Any], Any]) -> None:
        self.trainer_attr = trainer_attr
        self.check = check

    def __set_name__(self, owner: type, name: str) -> None:
        self.private = "_" + name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        trainer = obj.__dict__.get("trainer")
        if trainer is not None:
            return obj._trainer_setting(self.trainer_attr)
        return obj.__dict__[self.private]

    def __set__(self, obj: Any, value: Any) -> None:
        value = self.check(value)
        obj.__dict__[self.private] = value
        if obj.__dict__.get("trainer") is not None:
            obj._set_trainer_setting(self.trainer_attr, value)


class WrapperState:
    """The dynamics model, its trainer and the settings a learner may change between rollouts.

    With ``model_fit="background"`` the model's fit on a rollout runs on a thread of its own
    (:class:`~wrappers.background_fit.BackgroundFit`), with ``"process"`` in a worker process
    (:class:`~wrappers.process_fit.ProcessFit`; both through
    :class:`~wrappers.deferred_fit.DeferredFit`), until it is joined: a trainer setting
    changed meanwhile is kept and handed to the trainer after the fit (it applies to the next
    fit, as it would in sequence), and :meth:`state_dict` and :meth:`load_state_dict` join the
    fit first.

    Attributes:
        dynamics_model: the model (``None`` for ``target="model_free"``).
        trainer: its :class:`~wrappers.model_trainer.DynamicsModelTrainer` (``None`` without
            a model).
    """

    dynamics_model: nn.Module | None
    trainer: DynamicsModelTrainer | None
    device: torch.device

    def _init_settings(
        self, *, alpha: float, model_epochs: int, model_minibatches: int,
        model_loss_coef: float, model_max_grad_norm: float | None,
        autocast_dtype: torch.dtype | None, model_fit: str = "inline",
    ) -> None:
        """Checks and keeps the settings (before the trainer exists)."""
        self.trainer = None
        self._fits = DeferredFit(model_fit)
        self.model_fit = self._fits.mode
        self.model_epochs = model_epochs
        self.model_minibatches = model_minibatches
        self.model_loss_coef = model_loss_coef
        self.model_max_grad_norm = model_max_grad_norm
        self.autocast_dtype = autocast_dtype
        self.alpha = alpha

    def _init_model(
        self, dynamics_model: nn.Module | None, *, model_lr: float, seed: int | None,
        obs_scale: float, objective: str, compile_mode: str,
    ) -> None:
        """Moves the model to :attr:`device` and builds its trainer (none without a model)."""
        self.dynamics_model = None
        if dynamics_model is not None:
            self.dynamics_model = check_module("dynamics_model", dynamics_model).to(self.device)
            self.trainer = DynamicsModelTrainer(
                self.dynamics_model,
                lr=model_lr,
                epochs=self._model_epochs,
                minibatches=self._model_minibatches,
                loss_coef=self._model_loss_coef,
                max_grad_norm=self._model_max_grad_norm,
                seed=seed,
                autocast_dtype=self._autocast_dtype,
                obs_scale=obs_scale,
                objective=objective,
                compile_mode=compile_mode,
            )
            self._generator = self.trainer.generator
        else:
            # Never drawn from without a model; kept so that checkpoints have one format.
            self._generator = shuffle_generator(seed)
        self._model_lr = float(model_lr)

    def _train_model(self, rollout: Rollout) -> float:
        """One update of the dynamics model on the rollout (NaN when there is none)."""
        if self.trainer is None:
            return float("nan")
        return self.trainer.fit(rollout)

    def _train_model_in_background(self, rollout: Rollout, info: dict[str, Any]) -> None:
        """Starts the update of :meth:`_train_model` on a copy of the rollout, on the fit's
        thread or in its process; ``info`` gets its ``model_train_loss`` and
        ``model_train_time_s`` when it is joined (NaN until then)."""
        if self.trainer is None:
            info["model_train_loss"] = info["model_train_time_s"] = float("nan")
            return
        self._fits.start(self.trainer, rollout, info)

    def wait_model_fit(self) -> ModelFit | None:
        """Waits for the model's fit in flight (``"background"`` or ``"process"``), fills its
        rollout's ``info`` with its loss and seconds and returns them; ``None`` when no fit is
        in flight. Call it before reading the model or its optimizer from outside.
        Interrupted while it waits (``KeyboardInterrupt``), the fit stays in flight, and the
        next call waits for it."""
        return self._fits.join()

    def _trainer_setting(self, attr: str) -> Any:
        """A trainer setting as set last (a pending one, while a fit is in flight)."""
        return self._fits.setting(self.trainer, attr)

    def _set_trainer_setting(self, attr: str, value: Any) -> None:
        """Sets a trainer setting now, or after the fit in flight."""
        self._fits.set(self.trainer, attr, value)

    def close_model_fit(self) -> None:
        """Joins the fit in flight and stops its thread or process."""
        self._fits.close()

    # ------------------------------------------------------------------ settings
    @property
    def alpha(self) -> float:
        """The bonus coefficient ``α``; a learner may change it between rollouts."""
        return self._alpha

    @alpha.setter
    def alpha(self, value: float) -> None:
        self._alpha = check_non_negative("alpha", value)

    model_epochs = _TrainerSetting("epochs", lambda v: check_int("model_epochs", v, minimum=0))
    """Passes over each rollout when training the model (0 freezes it); the trainer's."""
    model_minibatches = _TrainerSetting(
        "minibatches", lambda v: check_int("model_minibatches", v)
    )
    """Minibatches per pass; the trainer's."""
    model_loss_coef = _TrainerSetting(
        "loss_coef", lambda v: check_non_negative("model_loss_coef", v)
    )
    """``c_T``; the trainer's."""
    model_max_grad_norm = _TrainerSetting(
        "max_grad_norm", lambda v: check_optional_positive("model_max_grad_norm", v)
    )
    """The model's gradient-norm clip, or ``None``; the trainer's."""
    autocast_dtype = _TrainerSetting("autocast_dtype", check_autocast_dtype)
    """The dynamics model's autocast dtype, for its predictions and its training."""

    @property
    def model_lr(self) -> float:
        """The dynamics model's learning rate; setting it updates the trainer's optimizer."""
        return self._trainer_setting("lr") if self.trainer is not None else self._model_lr

    @model_lr.setter
    def model_lr(self, value: float) -> None:
        self._model_lr = float(value)
        if self.trainer is not None:
            self._set_trainer_setting("lr", self._model_lr)

    @property
    def model_optimizer(self) -> torch.optim.Optimizer | None:
        """The dynamics model's optimizer (the trainer's); ``None`` without trainable model.
        While a fit is in flight it is being stepped: :meth:`wait_model_fit` first."""
        return self.trainer.optimizer if self.trainer is not None else None

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The dynamics model, its optimizer, ``α``, the model lr and the shuffling RNG (after
        the fit in flight)."""
        self.wait_model_fit()
        return {
            "dynamics_model": None
            if self.dynamics_model is None
            else self.dynamics_model.state_dict(),
            "model_optimizer": None
            if self.model_optimizer is None
            else self.model_optimizer.state_dict(),
            "alpha": self.alpha,
            "model_lr": self.model_lr,
            "generator": self._generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`state_dict` saved (after the fit in flight)."""
        self.wait_model_fit()
        if self.dynamics_model is not None and state.get("dynamics_model") is not None:
            self.dynamics_model.load_state_dict(state["dynamics_model"])
        if self.model_optimizer is not None and state.get("model_optimizer") is not None:
            self.model_optimizer.load_state_dict(state["model_optimizer"])
        self.alpha = state["alpha"]
        self.model_lr = state["model_lr"]
        self._generator.set_state(state["generator"])
