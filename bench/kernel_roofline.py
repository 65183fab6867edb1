"""How far each phase of an iteration is from what this machine's kernels do on its shapes.

For each phase (the rollout's policy forward, the advantage phase, the dynamics model's
training, the PPO update) :class:`KernelRecorder` runs the phase once and records every
convolution and matrix product it executes (``aten.convolution``, ``convolution_backward``,
``mm``, ``addmm``, ``bmm``): its shapes, strides, dtypes and multiply-adds (MACs, from
``torch.utils.flop_counter``'s formulas, i.e. from the shapes the modules actually run,
forward and backward). :func:`replay` then times each distinct call alone, on random tensors
of the same shapes and layout, in fp32 and in bf16: the rate "a plain convolution/matmul of
the same shapes reaches on this machine". Reported per phase:

* ``macs``: multiply-adds per iteration;
* ``achieved_gmacs``: ``macs`` / the phase's measured time (its rate, everything included);
* ``kernel_fp32_gmacs`` / ``kernel_bf16_gmacs``: ``macs`` / the time of its kernels alone;
* ``fp32_efficiency``: achieved / kernel fp32 rate (1.0: the phase is its kernels).

and, for scale, one 2048³ matrix product in fp32 and bf16.

    python bench/kernel_roofline.py --preset atari-nondecay --env Breakout --threads 2
    python bench/kernel_roofline.py --smoke --preset atari-nondecay --env Breakout

``bench/throughput.py`` runs the same for its train workers and prints it beside its phases.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

aten = torch.ops.aten
KERNEL_OPS = {
    aten.convolution: "conv",
    aten.convolution_backward: "conv_backward",
    aten.mm: "mm",
    aten.addmm: "addmm",
    aten.bmm: "bmm",
}
"""The operators counted (the multiply-adds of the networks); everything else is overhead."""

PHASES = ("policy", "advantages", "model_train", "ppo_update")
TIMER_OF_PHASE = {
    "policy": "time/policy_s",
    "advantages": "time/advantages_s",
    "model_train": "time/model_train_s",
    "ppo_update": "time/update_s",
}
"""The learner's per-iteration timer of each phase."""


def _spec(value: Any) -> Any:
    """A hashable stand-in for an argument: tensors by shape, strides and dtype."""
    if isinstance(value, torch.Tensor):
        return ("T", tuple(value.shape), tuple(value.stride()), str(value.dtype).split(".")[-1])
    if isinstance(value, (list, tuple)):
        return tuple(_spec(v) for v in value)
    return value


class KernelRecorder(TorchDispatchMode):
    """Records the convolutions and matrix products that run under it, with their MACs.

    ``calls[key]`` = (operator, argument specs, count, MACs per call); ``key`` is the
    operator and its arguments' specs, so identical calls are counted together.
    """

    def __init__(self) -> None:
        super().__init__()
        self.calls: dict[Any, list[Any]] = {}

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        packet = func.overloadpacket
        if packet in KERNEL_OPS:
            macs = flop_registry[packet](*args, **kwargs, out_val=out) // 2
            key = (func, _spec(args), _spec(tuple(sorted(kwargs.items()))))
            entry = self.calls.setdefault(key, [func, _spec(args), dict(kwargs), 0, macs])
            entry[3] += 1
        return out

    @property
    def macs(self) -> int:
        return int(sum(count * macs for _, _, _, count, macs in self.calls.values()))

    def by_op(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for func, _, _, count, macs in self.calls.values():
            name = KERNEL_OPS[func.overloadpacket]
            out[name] = out.get(name, 0) + count * macs
        return out


def _materialise(spec: Any, dtype: torch.dtype | None) -> Any:
    """Random tensors for the specs (floating ones in ``dtype`` when given), else values."""
    if isinstance(spec, tuple) and spec and spec[0] == "T":
        _, shape, stride, dt = spec
        real = getattr(torch, dt)
        if real.is_floating_point and dtype is not None:
            real = dtype
        # The storage the strides span (an expanded gradient has stride 0), filled, viewed.
        size = 1 + sum((n - 1) * st for n, st in zip(shape, stride, strict=True)) if all(
            shape) else 0
        storage = torch.empty(size, dtype=real)
        storage = storage.normal_() if real.is_floating_point else storage.zero_()
        return storage.as_strided(shape, stride)
    if isinstance(spec, tuple):
        return tuple(_materialise(s, dtype) for s in spec)
    return spec


def _median_time(fn: Callable[[], Any], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def replay(recorder: KernelRecorder, dtype: torch.dtype, repeats: int = 3) -> float:
    """Seconds the recorded kernels take alone, each call on fresh tensors of its shapes."""
    total = 0.0
    for func, arg_specs, kwargs, count, _ in recorder.calls.values():
        args = _materialise(arg_specs, dtype)
        with torch.no_grad():
            total += count * _median_time(
                lambda f=func, a=args, k=kwargs: f(*a, **k), repeats
            )
    return total


def matmul_peak(size: int, dtype: torch.dtype, repeats: int = 3) -> float:
    """GMAC/s of one ``size``³ matrix product in ``dtype``."""
    a = torch.randn(size, size).to(dtype)
    b = torch.randn(size, size).to(dtype)
    return size**3 / _median_time(lambda: a @ b, repeats) / 1e9


def record_iteration(preset: str, env: str, threads: int, overrides: list[str]) -> dict[str, Any]:
    """A trainer after one iteration, with that iteration's rollout and PPO-update arguments.

    ``{"trainer", "rollout", "update"}``: a ``preset`` trainer on ``env`` (CPU, ``threads``
    torch threads, ``overrides``) after one trained iteration; a copy of the rollout its
    wrapper handed to the dynamics model's trainer, and ``(args, kwargs)`` of its PPO
    update. Also used by ``bench/probes/model_phases.py``.
    """
    from pome_cli.learning.learner import PPOTrainer
    from pome_cli.runs import config as config_mod
    from pome_cli.runs.run_logger import RunLogger

    cfg = config_mod.resolve(  # the model's fit inline: the phases one after the other
        preset, overrides, {"env.id": env, "device": "cpu", "torch_threads": threads,
                            "model_fit": "inline"}
    )
    torch.manual_seed(cfg.seed)
    trainer = PPOTrainer(cfg)
    wrapper = trainer.envs.pome
    captured: dict[str, Any] = {}
    train_model = wrapper._train_model
    update = trainer.ppo_update

    def capture_rollout(rollout: Any) -> float:
        captured["rollout"] = rollout
        return train_model(rollout)

    def capture_update(*args: Any, **kwargs: Any) -> Any:
        captured["update"] = (copy.deepcopy(args), dict(kwargs))
        return update(*args, **kwargs)

    wrapper._train_model = capture_rollout
    trainer.ppo_update = capture_update
    with tempfile.TemporaryDirectory() as tmp:
        logger = RunLogger(Path(tmp), config={}, run_name="phases", tensorboard=False)
        trainer.train(Path(tmp), logger, max_iterations=1)
        logger.close()
    del wrapper._train_model
    trainer.ppo_update = update
    rollout = captured["rollout"]
    # The wrapper's buffers are reused by later steps: keep a copy of this rollout.
    captured["rollout"] = type(rollout)(
        **{k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in vars(rollout).items()}
    )
    captured["trainer"] = trainer
    return captured


def phase_runners(trainer: Any, rollout: Any, update: tuple[Any, dict[str, Any]]
                  ) -> dict[str, Callable[[], Any]]:
    """One run of each phase of ``trainer``'s iteration on a recorded rollout."""
    import wrappers

    wrapper = trainer.envs.pome
    args, kwargs = update
    # The update's first argument: the rollout's buffers (their ``obs``), or the observations.
    obs_buf = getattr(args[0], "obs", args[0])

    def policy() -> None:
        # no_grad, not inference_mode: a dispatch mode sees no operator under the latter.
        with torch.no_grad(), trainer.autocast():
            for t in range(obs_buf.shape[0]):
                trainer.agent(obs_buf[t])

    def advantages() -> None:
        wrappers.compute_pome(
            rollout,
            value_fn=wrapper.value_fn,
            dynamics_model=wrapper.dynamics_model,
            gamma=wrapper.gamma,
            gae_lambda=wrapper.gae_lambda,
            alpha=wrapper.alpha,
            target=wrapper.target,
            value_batch_size=wrapper.value_batch_size,
            autocast_dtype=wrapper.autocast_dtype,
            obs_scale=wrapper._obs_scale,
        )

    runners: dict[str, Callable[[], Any]] = {"policy": policy, "advantages": advantages}
    if wrapper.trainer is not None:
        runners["model_train"] = lambda: wrapper.trainer.fit(rollout)
    runners["ppo_update"] = lambda: trainer.ppo_update(*copy.deepcopy(args), **kwargs)
    return runners


def roofline(runners: dict[str, Callable[[], Any]], phase_seconds: dict[str, float],
             *, repeats: int = 3, peak_size: int = 2048) -> dict[str, Any]:
    """Per phase: MACs, achieved rate, the fp32 and bf16 rates of its kernels alone."""
    phases: dict[str, Any] = {}
    for name, run in runners.items():
        recorder = KernelRecorder()
        with recorder:
            run()
        fp32_s = replay(recorder, torch.float32, repeats)
        bf16_s = replay(recorder, torch.bfloat16, repeats)
        macs = recorder.macs
        seconds = phase_seconds.get(name)
        row: dict[str, Any] = {
            "macs": macs,
            "macs_by_op": recorder.by_op(),
            "kernels": len(recorder.calls),
            "kernel_calls": sum(entry[3] for entry in recorder.calls.values()),
            "phase_s": seconds,
            "kernel_fp32_s": fp32_s,
            "kernel_bf16_s": bf16_s,
            "kernel_fp32_gmacs": macs / fp32_s / 1e9 if fp32_s > 0 else None,
            "kernel_bf16_gmacs": macs / bf16_s / 1e9 if bf16_s > 0 else None,
        }
        if seconds:
            row["achieved_gmacs"] = macs / seconds / 1e9
            row["fp32_efficiency"] = fp32_s / seconds
        phases[name] = row
    return {
        "threads": torch.get_num_threads(),
        "matmul_peak_gmacs": {
            "size": peak_size,
            "fp32": matmul_peak(peak_size, torch.float32, repeats),
            "bf16": matmul_peak(peak_size, torch.bfloat16, repeats),
        },
        "phases": phases,
    }


def markdown(report: dict[str, Any]) -> str:
    peak = report["matmul_peak_gmacs"]
    lines = [
        f"Kernels alone vs the phases ({report['threads']} threads; one {peak['size']}³ "
        f"matmul: fp32 {peak['fp32']:.0f}, bf16 {peak['bf16']:.0f} GMAC/s):",
        "",
        "| phase | GMAC/it | phase s/it | achieved GMAC/s | its kernels fp32: s, GMAC/s "
        "| bf16: s, GMAC/s | phase / fp32 kernels |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, row in report["phases"].items():
        seconds = row.get("phase_s")
        achieved = row.get("achieved_gmacs")
        lines.append(
            f"| {name} | {row['macs'] / 1e9:.1f} | "
            + (f"{seconds:.3f}" if seconds else "—") + " | "
            + (f"{achieved:.0f}" if achieved else "—") + " | "
            f"{row['kernel_fp32_s']:.3f}, {row['kernel_fp32_gmacs'] or 0:.0f} | "
            f"{row['kernel_bf16_s']:.3f}, {row['kernel_bf16_gmacs'] or 0:.0f} | "
            + (f"{seconds / row['kernel_fp32_s']:.2f} ×" if seconds and row["kernel_fp32_s"]
               else "—") + " |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="atari-nondecay")
    parser.add_argument("--env", default="Breakout")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each phase")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: checks the plumbing")
    parser.add_argument("--override", action="append", default=[])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = list(args.override)
    if args.smoke:
        overrides += ["env.num_envs=2", "ppo.num_steps=16", "ppo.num_minibatches=2"]
        args.repeats = 1
    captured = record_iteration(args.preset, args.env, args.threads, overrides)
    trainer = captured["trainer"]
    runners = phase_runners(trainer, captured["rollout"], captured["update"])
    seconds = {name: _median_time(run, args.repeats) for name, run in runners.items()}
    report = roofline(runners, seconds, repeats=args.repeats,
                      peak_size=256 if args.smoke else 2048)
    trainer.close()
    report.update({"preset": args.preset, "env": args.env, "overrides": overrides})
    print(markdown(report))
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
