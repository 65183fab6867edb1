"""Produced docs/results/throughput/grid_model_layout.json (Performance, "MinAtar and CartPole").

The MinAtar grid model's fit and the advantage phase with the model's convolutions on
channels-last inputs (the current ``GridDynamicsModel.forward``) against the same model on
contiguous NCHW inputs (its concatenation of the grid and the action planes along NCHW's
channels, as it was before), in one process on one real rollout.

A ``minatar-pome`` trainer runs ``--warmup`` iterations to get a rollout of a policy and a model
that have learnt a little; then the two forwards are timed alternately (old, new, old, new …)
on that rollout: the model's fit (``DynamicsModelTrainer.fit``, the preset's 4 epochs × 4
minibatches) and ``compute_pome`` (the model's forward over the rollout, the critic's pass
over the predicted grids, the math). Reported: the median seconds of each and the median of
the per-round ratios new / old. One torch thread (the preset's).

    python bench/probes/grid_model_layout.py --rounds 12 \
        --json docs/results/throughput/grid_model_layout.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import _bench_path  # noqa: F401  (bench/ on sys.path for machine.py)
import torch
import torch.nn.functional as F
from machine import machine_info

from pome_cli.learning.learner import PPOTrainer
from pome_cli.runs import config as config_mod
from pome_cli.runs.run_logger import RunLogger
from wrappers import GridDynamicsModel
from wrappers.models.small import detached_features
from wrappers.pome_wrapper import compute_pome  # the name the wrapper calls


def nchw_forward(model: GridDynamicsModel, obs: torch.Tensor, actions: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The grid model's forward on contiguous NCHW tensors (the layout before)."""
    x = obs.permute(0, 3, 1, 2)
    batch, _, height, width = x.shape
    planes = F.one_hot(actions.long(), model.num_actions).to(x.dtype)
    planes = planes[:, :, None, None].expand(batch, model.num_actions, height, width)
    h = F.relu(model.hidden(torch.cat([x, planes], dim=1)))
    logits = model.grid_head(h) + model.skip_scale[None, :, None, None] * (x - 0.5)
    grid = torch.sigmoid(logits).permute(0, 2, 3, 1)
    features = detached_features(h) if model.detach_reward else h.flatten(1)
    return grid, model.reward_head(features).squeeze(-1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="MinAtar/Breakout-v1")
    parser.add_argument("--warmup", type=int, default=3, help="training iterations first")
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    cfg = config_mod.resolve("minatar-pome", ["model_fit=inline"], {"env.id": args.env})
    trainer = PPOTrainer(cfg)
    wrapper = trainer.envs.pome
    kept: dict[str, Any] = {}
    import wrappers.pome_wrapper as wrapper_module

    def keep(rollout: Any, **kwargs: Any) -> Any:
        kept["rollout"], kept["kwargs"] = rollout, kwargs
        return compute_pome(rollout, **kwargs)

    wrapper_module.compute_pome = keep
    with tempfile.TemporaryDirectory() as tmp:
        logger = RunLogger(Path(tmp), config={}, run_name="probe", tensorboard=False)
        trainer.train(Path(tmp), logger, max_iterations=args.warmup)
        logger.close()
    wrapper_module.compute_pome = compute_pome
    rollout, kwargs = kept["rollout"], kept["kwargs"]
    rollout = rollout.clone()  # the recorder's buffers are not this rollout's any more

    current = GridDynamicsModel.forward
    layouts = {"nchw": nchw_forward, "channels_last": current}
    seconds: dict[str, dict[str, list[float]]] = {name: {"fit": [], "advantages": []}
                                                  for name in layouts}
    try:
        for _ in range(args.rounds):
            for name, forward in layouts.items():
                GridDynamicsModel.forward = forward  # type: ignore[method-assign]
                started = time.perf_counter()
                wrapper.trainer.fit(rollout)  # type: ignore[union-attr]
                seconds[name]["fit"].append(time.perf_counter() - started)
                with torch.inference_mode():
                    started = time.perf_counter()
                    compute_pome(rollout, **kwargs)
                    seconds[name]["advantages"].append(time.perf_counter() - started)
    finally:
        GridDynamicsModel.forward = current  # type: ignore[method-assign]
        trainer.close()
    report: dict[str, Any] = {"machine": machine_info(), "env": args.env, "rounds": args.rounds,
                              "command": "python bench/probes/grid_model_layout.py "
                                         f"--rounds {args.rounds}"}
    for phase in ("fit", "advantages"):
        old, new = seconds["nchw"][phase], seconds["channels_last"][phase]
        report[phase] = {
            "nchw_s": statistics.median(old), "channels_last_s": statistics.median(new),
            "paired_ratio": statistics.median(b / a for a, b in zip(old, new, strict=True)),
        }
        print(f"{phase}: NCHW {report[phase]['nchw_s'] * 1e3:.1f} ms, channels-last "
              f"{report[phase]['channels_last_s'] * 1e3:.1f} ms, paired "
              f"{report[phase]['paired_ratio']:.3f}")
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
