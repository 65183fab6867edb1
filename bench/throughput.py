"""Training throughput of the presets, the raw env ceiling, and Stable-Baselines3's PPO as a peer.

Each measurement runs in its own subprocess (its own peak memory, threads and warm-up), and
the measurements alternate A B C A B C … so that drift of the machine's speed affects all
alike. Reported: median agent steps per second (SPS) over the repeats, per-phase seconds per
iteration, ratios, peak RSS (and CUDA max allocated on GPU), and the machine.

    python bench/throughput.py                        # Atari (Breakout), MinAtar, CartPole
    python bench/throughput.py --suites mujoco --repeats 5 --iterations 3   # HalfCheetah-v4
    python bench/throughput.py --suites atari --env Pong --repeats 5 --iterations 8
    python bench/throughput.py --device cuda --json bench.json --markdown bench.md
    python bench/throughput.py --smoke                # seconds: checks the plumbing only

SB3 runs only with the ``bench`` extra installed (``pip install -e ".[bench]"``); only its
wall time is compared: on Atari with rl-zoo3's Atari settings on the same game and step count,
on MuJoCo with the ``mujoco-ppo`` settings (1 env × 2048 steps, 10 epochs × 32 minibatches,
``MlpPolicy`` 64-64, ``VecNormalize`` of observations and rewards, the preset's torch threads).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

from machine import machine_info  # bench/machine.py, beside this script
from throughput_workers import PHASES, measure  # beside this script

ROOFLINE_TIMERS = {"policy": "time/policy_s", "advantages": "time/advantages_s",
                   "model_train": "time/model_train_s", "ppo_update": "time/update_s"}
"""kernel_roofline's phases and the learner's timer of each."""

SUITES = {
    "atari": ("atari-ppo", "atari-nondecay", "atari-model-based"),
    "minatar": ("minatar-ppo", "minatar-pome"),
    "cartpole": ("cartpole-ppo", "cartpole-pome"),
    "mujoco": ("mujoco-ppo", "mujoco-pome"),
}
SUITE_ENVS = {"atari": "Breakout", "minatar": "MinAtar/Breakout-v1", "cartpole": "CartPole-v1",
              "mujoco": "HalfCheetah-v4"}
SB3_SUITES = ("atari", "mujoco")
"""The suites with an SB3 PPO peer."""


def run_worker(kind: str, payload: dict[str, Any], timeout: float) -> dict[str, Any]:
    """Runs one measurement in a fresh interpreter and returns its JSON result."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind,
           "--payload", json.dumps(payload)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return {"error": tail}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def summarise(name: str, results: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in results if "sps" in r]
    out: dict[str, Any] = {"name": name, "repeats": len(ok),
                           "errors": [r.get("error") or r.get("skipped") for r in results
                                      if "sps" not in r]}
    sps = [r["sps"] for r in ok]
    out["sps_median"] = _median(sps)
    out["sps_min"] = min(sps) if sps else float("nan")
    out["sps_max"] = max(sps) if sps else float("nan")
    out["sps_all"] = sps
    out["peak_rss_mb"] = max((r["peak_rss_mb"] for r in ok), default=float("nan"))
    cuda = [r["cuda_peak_mb"] for r in ok if r.get("cuda_peak_mb") is not None]
    out["cuda_peak_mb"] = max(cuda) if cuda else None
    if ok and "phases" in ok[0]:
        out["phases"] = {p: _median([r["phases"][p] for r in ok]) for p in PHASES}
        out["wall_s_per_iteration"] = _median([r["wall_s_per_iteration"] for r in ok])
        out["model_fit"] = ok[0].get("model_fit")
    rooflines = [r["roofline"] for r in ok if "roofline" in r]
    if rooflines:
        out["roofline"] = rooflines[0]
        # The rates at the phases' median times over all repeats.
        for name, row in out["roofline"]["phases"].items():
            seconds = out["phases"].get(ROOFLINE_TIMERS[name])
            if seconds:
                row["phase_s"] = seconds
                row["achieved_gmacs"] = row["macs"] / seconds / 1e9
                row["fp32_efficiency"] = row["kernel_fp32_s"] / seconds
    return out


def _preset_threads(preset: str, env: str, overrides: list[str]) -> int:
    """The preset's ``torch_threads`` (0: torch's default)."""
    from pome_cli.runs import config as config_mod

    return config_mod.resolve(preset, overrides, {"env.id": env}).torch_threads


def run_suite(suite: str, args: argparse.Namespace) -> dict[str, Any]:
    presets = SUITES[suite]
    if args.presets:
        # PRESET or PRESET+KEY=VALUE+...: a preset with overrides of its own, in the order given
        chosen = [t for t in args.presets.split(",") if t.split("+")[0] in presets]
        presets = tuple(chosen) or presets
    baseline = presets[0].split("+")[0]  # the first row's preset, without its own overrides
    env = args.env if (suite == "atari" and args.env) else SUITE_ENVS[suite]
    if suite == "minatar" and args.minatar_env:
        env = args.minatar_env
    overrides = list(args.override)
    if args.smoke:
        overrides += ["ppo.num_steps=16", "env.num_envs=2", "ppo.num_minibatches=2"]
    iterations = 1 if args.smoke else args.iterations
    warmup = 1 if args.smoke else args.warmup
    names = ["raw-env", *presets] + (["sb3-ppo"] if suite in SB3_SUITES and args.sb3 else [])
    results: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for rep in range(args.repeats):
        for name in names:
            if name == "raw-env":
                payload = {"preset": baseline, "env": env, "overrides": overrides,
                           "steps": 2048 if args.smoke else args.raw_steps}
                res = run_worker("raw_env", payload, args.timeout)
            elif name == "sb3-ppo":
                payload = {"env": env, "iterations": iterations, "warmup": warmup,
                           "device": args.device}
                if suite == "mujoco":
                    payload["threads"] = _preset_threads(baseline, env, overrides)
                    payload["num_steps"] = 64 if args.smoke else 2048
                    res = run_worker("sb3_mujoco", payload, args.timeout)
                else:
                    res = run_worker("sb3", payload, args.timeout)
            else:
                preset, *own = name.split("+")
                payload = {"preset": preset, "env": env, "iterations": iterations,
                           "warmup": warmup, "device": args.device,
                           "overrides": [*overrides, *own],
                           "roofline": args.roofline and rep == 0,
                           # A 2048³ bf16 product takes minutes without native bf16.
                           "peak_size": 256 if args.smoke else 2048}
                res = run_worker("train", payload, args.timeout)
            results[name].append(res)
            shown = f"{res['sps']:,.0f} SPS" if "sps" in res else res
            print(f"[{suite} rep {rep + 1}/{args.repeats}] {name}: {shown}", file=sys.stderr,
                  flush=True)
    rows = {name: summarise(name, res) for name, res in results.items()}
    base = rows[presets[0]]["sps_median"]
    ratios = {f"{p}/{presets[0]}": rows[p]["sps_median"] / base for p in presets[1:]}
    ratios[f"{presets[0]}/raw-env"] = base / rows["raw-env"]["sps_median"]
    if "sb3-ppo" in rows and rows["sb3-ppo"]["repeats"]:
        ratios[f"{presets[0]}/sb3-ppo"] = base / rows["sb3-ppo"]["sps_median"]
    paired = {key: paired_ratio(results[key.split("/")[0]], results[key.split("/")[1]])
              for key in ratios}
    return {"suite": suite, "env": env, "iterations": iterations, "warmup": warmup,
            "overrides": overrides, "rows": rows, "ratios": ratios,
            "paired_ratios": paired}


def paired_ratio(numerator: list[dict[str, Any]], denominator: list[dict[str, Any]]
                 ) -> float | None:
    """Median over repeats of the ratio of two runs measured in the same repeat.

    Runs of one repeat follow each other within minutes, so their ratio is less exposed to
    the machine's drift than the ratio of the medians; ``None`` when no repeat has both.
    """
    ratios = [a["sps"] / b["sps"] for a, b in zip(numerator, denominator, strict=True)
              if "sps" in a and "sps" in b and b["sps"] > 0]
    return statistics.median(ratios) if ratios else None


def markdown(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [f"Machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']} "
             f"({m['torch_threads']} threads), device {m['device']}"
             + (f", GPU {m['gpu']}" if m["gpu"] else ""), ""]
    for suite in report["suites"]:
        lines += [f"### {suite['suite']}: {suite['env']} ({suite['iterations']} timed "
                  f"iterations after {suite['warmup']} warm-up, "
                  f"{report['repeats']} repeats alternated)", "",
                  "| run | SPS median | min–max | env s/it | policy s/it | advantages s/it "
                  "| model train s/it | PPO update s/it | fit wait s/it | wall s/it "
                  "| peak RSS MB |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for name, row in suite["rows"].items():
            ph = row.get("phases") or {}
            cells = [f"{ph[p]:.3f}" if p in ph else "—" for p in PHASES]
            wall = row.get("wall_s_per_iteration")
            cells.append(f"{wall:.3f}" if wall is not None else "—")
            if not row["repeats"]:
                lines.append(f"| {name} | — | {'; '.join(map(str, row['errors']))} |"
                             + " |" * 9)
                continue
            lines.append(f"| {name} | {row['sps_median']:,.0f} | {row['sps_min']:,.0f}–"
                         f"{row['sps_max']:,.0f} | " + " | ".join(cells)
                         + f" | {row['peak_rss_mb']:,.0f} |")
        lines.append("")
        lines.append("Ratios of the medians: " + ", ".join(f"{k} = {v:.2f}" for k, v in
                                                          suite["ratios"].items()))
        lines.append("")
        paired = suite.get("paired_ratios") or {}
        lines.append("Median of the per-repeat ratios: " + ", ".join(
            f"{k} = {v:.2f}" if v is not None else f"{k} = —" for k, v in paired.items()))
        lines.append("")
        for name, row in suite["rows"].items():
            if "roofline" in row:
                import kernel_roofline  # bench/kernel_roofline.py, beside this script

                lines += [f"#### {name}: multiply-adds per phase and the rates reached", "",
                          kernel_roofline.markdown(row["roofline"]), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suites", default="atari,minatar,cartpole",
                        help="comma-separated: atari, minatar, cartpole, mujoco")
    parser.add_argument("--env", default=None, help="Atari game (default Breakout)")
    parser.add_argument("--minatar-env", default=None, help="MinAtar id")
    parser.add_argument("--repeats", type=int, default=3, help="A B C rounds")
    parser.add_argument("--iterations", type=int, default=5, help="timed iterations per run")
    parser.add_argument("--warmup", type=int, default=1, help="untimed iterations first")
    parser.add_argument("--raw-steps", type=int, default=20_000, help="raw-env agent steps")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--presets", default=None,
                        help="comma-separated subset of each suite's presets, in the order "
                             "given (the first is the baseline of the ratios); PRESET+KEY=VALUE"
                             "+... runs a preset with overrides of its own, e.g. "
                             "minatar-pome+model_fit=inline")
    parser.add_argument("--no-sb3", dest="sb3", action="store_false", help="skip the SB3 peer")
    parser.add_argument("--no-roofline", dest="roofline", action="store_false",
                        help="skip counting each phase's multiply-adds and timing its kernels "
                             "alone (bench/kernel_roofline.py; done in the first repeat)")
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                        help="config override for every preset (repeatable)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: plumbing check")
    parser.add_argument("--timeout", type=float, default=3600)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--payload", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        out = measure(args.worker, json.loads(args.payload))
        print(json.dumps(out))
        return 0

    if args.smoke:
        args.repeats = 1
    suites = [s.strip() for s in args.suites.split(",") if s.strip()]
    unknown = [s for s in suites if s not in SUITES]
    if unknown:
        parser.error(f"unknown suite(s) {unknown}; choose from {sorted(SUITES)}")
    report = {"machine": machine_info(args.device), "repeats": args.repeats,
              "command": " ".join([Path(sys.argv[0]).name, *(argv or sys.argv[1:])]),
              "suites": [run_suite(s, args) for s in suites]}
    text = markdown(report)
    print(text)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    if args.markdown:
        args.markdown.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
