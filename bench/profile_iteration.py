"""Where one training iteration's CPU time goes, operator by operator, phase by phase.

For each preset and game a :class:`pome_cli.learning.learner.PPOTrainer` is built from
``pome_cli.runs.config.resolve(preset, overrides, {"env.id": game, ...})``, trains one warm-up
iteration, then one more under ``torch.profiler.profile(activities=[CPU], record_shapes=True)``.
No library code is modified: the phases are marked from the outside by wrapping instance
methods and attributes (and ``wrappers.pome_core._model_evaluation``,
``pome_cli.learning.checkpointing.save_checkpoint``, restored afterwards) in
``torch.profiler.record_function("phase/...")`` ranges:

* ``phase/env``: the raw vector env's ``step`` (ALE; its work is outside torch's operators);
* ``phase/policy``: the agent's forward pass in the rollout;
* ``phase/advantages``: the wrapper's end-of-rollout work (``_finish_rollout``) less model
  training: the POME/GAE math, with sub-phases ``phase/advantages/model_forward``
  (``_model_evaluation``: T̂, r̂ and L_T over the rollout) and ``phase/advantages/values``
  (every ``value_fn`` pass the wrapper makes: predicted states, truncated final observations);
* ``phase/model_train``: ``DynamicsModelTrainer.fit`` (preparing the model's inputs,
  shuffling and gathering the minibatches, backward, gradient clipping, ``zero_grad``), with
  sub-phases ``phase/model_train/forward`` (the model's ``training_errors_from``,
  ``training_errors`` or ``forward``, whichever the trainer calls) and
  ``phase/model_train/optimizer`` (Adam's ``step``);
* ``phase/update``: ``PPOTrainer.ppo_update`` (PPO loss, backward, clipping, shuffling), with
  ``phase/update/forward`` (the agent's forward) and ``phase/update/optimizer``;
* ``phase/checkpoint``: the checkpoint ``train`` writes when it pauses;
* ``(unlabelled)``: the rest (the rollout loop's own tensor work, action sampling, logging).

Every operator is attributed to its innermost enclosing phase; a phase's time is its ranges'
time less that of the phases nested in it. Reported per phase: that time, the operators' self
CPU time summed, and the top ``--top`` operators by self CPU time (calls, self CPU total, and
for the top ones the input shapes that took the most time).

    python bench/profile_iteration.py --presets atari-ppo,atari-nondecay \\
        --envs Breakout,Seaquest --top 8 --markdown docs/results/profile/iteration_fp32.md \\
        --json docs/results/profile/iteration_fp32.json
    python bench/profile_iteration.py --precision bf16 --presets atari-nondecay
    python bench/profile_iteration.py --smoke --presets atari-nondecay --envs Breakout

The times are CPU wall times of one iteration under the profiler (which adds overhead per
operator): other load on the machine shows up in them. Use them for proportions.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from machine import machine_info  # bench/machine.py, beside this script
from torch.profiler import ProfilerActivity, profile, record_function

PHASES = (
    "phase/env",
    "phase/policy",
    "phase/advantages",
    "phase/advantages/model_forward",
    "phase/advantages/values",
    "phase/model_train",
    "phase/model_train/forward",
    "phase/model_train/optimizer",
    "phase/update",
    "phase/update/forward",
    "phase/update/optimizer",
    "phase/checkpoint",
)
UNLABELLED = "(unlabelled)"
SMOKE_OVERRIDES = ["env.num_envs=2", "ppo.num_steps=16"]
SHAPES_SHOWN = 3
"""How many input-shape variants are listed for each of the top operators."""
SHAPES_FOR_TOP = 4
"""Input shapes are listed for this many of each phase's top operators."""


def labelled(name: str, method: Callable[..., Any]) -> Callable[..., Any]:
    """``method`` run inside ``record_function(name)``."""

    def shim(*args: Any, **kwargs: Any) -> Any:
        with record_function(name):
            return method(*args, **kwargs)

    return shim


@contextlib.contextmanager
def phase_labels(trainer: Any) -> Iterator[None]:
    """Marks the phases of ``trainer``'s iterations (see the module docstring); undoes it."""
    from pome_cli.learning import checkpointing
    from wrappers import pome_core

    wrapper = trainer.envs.pome
    in_update = [False]
    agent_forward = trainer.agent.forward

    def forward(*args: Any, **kwargs: Any) -> Any:
        name = "phase/update/forward" if in_update[0] else "phase/policy"
        with record_function(name):
            return agent_forward(*args, **kwargs)

    update = trainer.ppo_update

    def update_shim(*args: Any, **kwargs: Any) -> Any:
        in_update[0] = True
        try:
            with record_function("phase/update"):
                return update(*args, **kwargs)
        finally:
            in_update[0] = False

    # (object, attribute, its own value before, if any) set on an instance
    patched: list[tuple[Any, str, Any]] = []
    missing = object()

    def patch(obj: Any, attr: str, value: Any) -> None:
        patched.append((obj, attr, vars(obj).get(attr, missing)))
        setattr(obj, attr, value)

    patch(trainer.agent, "forward", forward)
    patch(trainer, "ppo_update", update_shim)
    patch(trainer.optimizer, "step", labelled("phase/update/optimizer", trainer.optimizer.step))
    patch(trainer.envs.raw, "step", labelled("phase/env", trainer.envs.raw.step))
    patch(wrapper, "_finish_rollout", labelled("phase/advantages", wrapper._finish_rollout))
    patch(wrapper, "value_fn", labelled("phase/advantages/values", wrapper.value_fn))
    model_trainer = wrapper.trainer
    if model_trainer is not None:
        patch(model_trainer, "fit", labelled("phase/model_train", model_trainer.fit))
        model = model_trainer.model
        # What the trainer calls per minibatch: the prepared path, training_errors, forward.
        name = next(n for n in ("training_errors_from", "training_errors", "forward")
                    if hasattr(model, n))
        patch(model, name, labelled("phase/model_train/forward", getattr(model, name)))
        if model_trainer.optimizer is not None:
            opt = model_trainer.optimizer
            patch(opt, "step", labelled("phase/model_train/optimizer", opt.step))
    original_evaluation = pome_core._model_evaluation
    original_save = checkpointing.save_checkpoint
    # compute_pome and the learner's checkpoints look these names up in their modules at each
    # call.
    pome_core._model_evaluation = labelled("phase/advantages/model_forward", original_evaluation)
    checkpointing.save_checkpoint = labelled("phase/checkpoint", original_save)
    try:
        yield
    finally:
        pome_core._model_evaluation = original_evaluation
        checkpointing.save_checkpoint = original_save
        for obj, attr, own in reversed(patched):
            if own is missing:
                delattr(obj, attr)  # the instance attribute goes; the class's method shows again
            else:
                setattr(obj, attr, own)


def _phase_of(event: Any) -> str:
    """The innermost ``phase/...`` range enclosing ``event`` (not ``event`` itself)."""
    parent = event.cpu_parent
    while parent is not None:
        if parent.name.startswith("phase/"):
            return parent.name
        parent = parent.cpu_parent
    return UNLABELLED


def _shape_key(shapes: Any) -> str:
    return str([list(s) if isinstance(s, (list, tuple)) else s for s in (shapes or [])])


def summarise(events: Any, top: int, iteration_ms: float) -> dict[str, Any]:
    """Per phase: its exclusive time, its operators' self CPU, the top operators."""
    range_ms: dict[str, float] = defaultdict(float)
    nested_ms: dict[str, float] = defaultdict(float)
    ranges: dict[str, int] = defaultdict(int)
    ops: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    for ev in events:
        if ev.device_type != torch.autograd.DeviceType.CPU:
            continue
        phase = _phase_of(ev)
        if ev.name.startswith("phase/"):
            ranges[ev.name] += 1
            range_ms[ev.name] += ev.cpu_time_total / 1e3
            nested_ms[phase] += ev.cpu_time_total / 1e3
            continue
        if ev.name.startswith("ProfilerStep"):
            continue
        row = ops[phase].setdefault(
            ev.name, {"name": ev.name, "calls": 0, "self_cpu_ms": 0.0, "by_shape": {}}
        )
        self_ms = ev.self_cpu_time_total / 1e3
        row["calls"] += 1
        row["self_cpu_ms"] += self_ms
        shape = row["by_shape"].setdefault(
            _shape_key(ev.input_shapes), {"calls": 0, "self_cpu_ms": 0.0}
        )
        shape["calls"] += 1
        shape["self_cpu_ms"] += self_ms
    phases: dict[str, Any] = {}
    labelled_total = sum(range_ms[p] - nested_ms[p] for p in range_ms)
    for phase in (*PHASES, UNLABELLED):
        if phase == UNLABELLED:
            exclusive = iteration_ms - labelled_total
        elif phase in ranges:
            exclusive = range_ms[phase] - nested_ms[phase]
        else:
            continue
        rows = sorted(ops[phase].values(), key=lambda r: -r["self_cpu_ms"])
        out_rows = []
        for rank, row in enumerate(rows[:top]):
            entry = {"name": row["name"], "calls": row["calls"],
                     "self_cpu_ms": round(row["self_cpu_ms"], 3)}
            if rank < SHAPES_FOR_TOP:
                shapes = sorted(row["by_shape"].items(), key=lambda kv: -kv[1]["self_cpu_ms"])
                entry["input_shapes"] = [
                    {"shapes": key, "calls": v["calls"], "self_cpu_ms": round(v["self_cpu_ms"], 3)}
                    for key, v in shapes[:SHAPES_SHOWN]
                ]
            out_rows.append(entry)
        phases[phase] = {
            "ranges": ranges.get(phase, 0),
            "total_ms": round(exclusive, 3),
            "range_ms": round(range_ms.get(phase, exclusive), 3),
            "ops_self_cpu_ms": round(sum(r["self_cpu_ms"] for r in rows), 3),
            "num_ops": len(rows),
            "ops": out_rows,
        }
    return phases


def profile_one(preset: str, env: str, args: argparse.Namespace) -> dict[str, Any]:
    """Builds the trainer, trains a warm-up iteration, profiles the next one."""
    from pome_cli.learning.learner import PPOTrainer
    from pome_cli.runs import config as config_mod
    from pome_cli.runs.run_logger import RunLogger

    overrides = list(args.override) + (SMOKE_OVERRIDES if args.smoke else [])
    # The model's fit inline: each phase on this thread's timeline, one after the other.
    options: dict[str, Any] = {"env.id": env, "device": "cpu", "torch_threads": args.threads,
                               "model_fit": "inline"}
    if args.precision is not None:
        options["precision"] = args.precision
    cfg = config_mod.resolve(preset, overrides, options)
    torch.manual_seed(cfg.seed)
    trainer = PPOTrainer(cfg)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            logger = RunLogger(Path(tmp), config={}, run_name="profile", tensorboard=False)
            if args.warmup > 0:
                trainer.train(Path(tmp), logger, max_iterations=args.warmup)
            rows: list[dict[str, Any]] = []
            with phase_labels(trainer), profile(
                activities=[ProfilerActivity.CPU], record_shapes=True
            ) as prof:
                start = time.perf_counter()
                trainer.train(Path(tmp), logger, max_iterations=1, on_iteration=rows.append)
                iteration_ms = 1e3 * (time.perf_counter() - start)
            logger.close()
        phases = summarise(prof.events(), args.top, iteration_ms)
    finally:
        trainer.close()
    timers = {k: v for k, v in rows[-1].items() if k.startswith("time/")} if rows else {}
    return {
        "preset": preset,
        "env": env,
        "overrides": overrides,
        "precision": trainer.precision,
        "target": cfg.pome.target,
        "num_envs": cfg.env.num_envs,
        "num_steps": cfg.ppo.num_steps,
        "iteration_ms": round(iteration_ms, 3),
        "trainer_timers_s": timers,
        "phases": phases,
    }


def markdown(report: dict[str, Any]) -> str:
    """The report as markdown: the machine, then per preset/game a phase table, op tables."""
    m = report["machine"]
    lines = [
        f"Machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']} with "
        f"{m['torch_threads']} threads, oneDNN {'on' if m['onednn'] else 'off'}, "
        f"python {m['python']}.",
        "",
        f"Command: `{report['command']}`",
        "",
    ]
    for run in report["runs"]:
        lines += [
            f"## {run['preset']} / {run['env']} ({run['precision']}, target {run['target']}, "
            f"{run['num_envs']} envs x {run['num_steps']} steps)",
            "",
            f"Profiled iteration: {run['iteration_ms']:.0f} ms (under the profiler).",
            "",
            "| phase | ms (excl. nested phases) | ops self CPU ms | ops |",
            "|---|---:|---:|---:|",
        ]
        for phase, p in run["phases"].items():
            lines.append(
                f"| {phase} | {p['total_ms']:.1f} | {p['ops_self_cpu_ms']:.1f} | {p['num_ops']} |"
            )
        lines.append("")
        for phase, p in run["phases"].items():
            if not p["ops"]:
                continue
            lines += [
                f"### {phase}: {p['total_ms']:.1f} ms",
                "",
                "| operator | calls | self CPU ms | top input shapes (calls, self ms) |",
                "|---|---:|---:|---|",
            ]
            for op in p["ops"]:
                shapes = "<br>".join(
                    f"`{s['shapes']}` ({s['calls']}, {s['self_cpu_ms']:.1f})"
                    for s in op.get("input_shapes", [])
                )
                lines.append(
                    f"| `{op['name']}` | {op['calls']} | {op['self_cpu_ms']:.1f} | {shapes} |"
                )
            lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="atari-ppo,atari-nondecay")
    parser.add_argument("--envs", default="Breakout,Seaquest")
    parser.add_argument("--top", type=int, default=8, help="operators listed per phase")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--warmup", type=int, default=1, help="iterations before the profile")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default=None,
                        help="override the presets' precision (theirs: fp32)")
    parser.add_argument("--smoke", action="store_true",
                        help=f"tiny sizes ({' '.join(SMOKE_OVERRIDES)}): checks the plumbing")
    parser.add_argument("--override", action="append", default=[],
                        help="a config override key=value (repeatable)")
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    info = machine_info()
    words = argv if argv is not None else sys.argv[1:]
    command = " ".join(["python bench/profile_iteration.py", *map(shlex.quote, words)])
    report: dict[str, Any] = {"machine": info, "command": command, "runs": []}
    start = time.perf_counter()
    for preset in args.presets.split(","):
        for env in args.envs.split(","):
            run = profile_one(preset, env, args)
            report["runs"].append(run)
            print(f"  done: {preset} / {env}, {time.perf_counter() - start:.0f} s", flush=True)
    text = markdown(report)
    print()
    print(text)
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text + "\n")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
