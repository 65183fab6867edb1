"""MkDocs hook: the titles of the results' generated pages.

Some pages of ``docs/results/`` are written by tools, not by hand: the tables of
``bench/throughput.py`` and ``bench/profile_iteration.py`` (``--markdown``), which have no
``# Title`` line, so MkDocs would name them after their file ("Mujoco iteration"), and the
reports of ``pome report``, whose heading names the run directories they were made from
("Sweep report: docs/results/…"; two reports of one directory read the same). This hook gives
each its title from ``TITLES`` (by its path under ``docs/``), so that a rerun of the tool keeps
it. A report's ``# Sweep report: …`` heading is replaced by the title, the run directories it
named kept in a line below it; any other page gets the title as its ``meta`` title (the
browser's, the search's), which Material for MkDocs also shows as the heading of a page that
has none.

A generated page missing from ``TITLES`` keeps MkDocs's title, and
``tests/project/test_docs_site.py`` fails on it (a title made from a file name or a path).
"""

from __future__ import annotations

import re

_PROFILE = "Profile of one iteration"
_THROUGHPUT = "Throughput"

TITLES: dict[str, str] = {
    # bench/profile_iteration.py --markdown
    "results/profile/after_fp32_threads1.md":
        f"{_PROFILE}: atari-nondecay after the changes, fp32, 1 thread",
    "results/profile/before_fp32_threads1.md":
        f"{_PROFILE}: atari-nondecay before the changes, fp32, 1 thread",
    "results/profile/iteration_bf16.md": f"{_PROFILE}: atari-nondecay on Breakout, bf16",
    "results/profile/iteration_fp32.md": f"{_PROFILE}: atari-ppo and atari-nondecay, fp32",
    "results/profile/iteration_fp32_threads1.md":
        f"{_PROFILE}: atari-nondecay on Breakout, fp32, 1 thread",
    "results/profile/mujoco_iteration.md":
        f"{_PROFILE}: mujoco-ppo and mujoco-pome on HalfCheetah",
    # bench/throughput.py --markdown
    "results/profile/throughput_after_2threads_0412.md":
        f"{_THROUGHPUT} after the profile's changes: the quiet run (04:12)",
    "results/profile/throughput_after_loaded.md":
        f"{_THROUGHPUT} after the profile's changes: a loaded run (04:26)",
    "results/profile/throughput_after_quiet.md":
        f"{_THROUGHPUT} after the profile's changes: the load returning (05:19)",
    "results/throughput/atari_default.md": f"{_THROUGHPUT}: the Atari presets, bf16 (2026-12-14)",
    "results/throughput/atari_default_rerun.md":
        f"{_THROUGHPUT}: the Atari presets, bf16, a rerun (2026-12-14)",
    "results/throughput/atari_fp32.md": f"{_THROUGHPUT}: the Atari presets, fp32",
    "results/throughput/atari_model_epochs1.md":
        f"{_THROUGHPUT}: atari-nondecay with one model epoch",
    "results/throughput/atari_model_fit.md":
        f"{_THROUGHPUT}: the Atari model's fit inline and in the background",
    "results/throughput/atari_ppo_no_channels_last.md":
        f"{_THROUGHPUT}: atari-ppo without channels-last",
    "results/throughput/cartpole_model_fit.md":
        f"{_THROUGHPUT}: the CartPole model's fit inline and in the background",
    "results/throughput/cartpole_process.md":
        f"{_THROUGHPUT}: the CartPole model's fit in a process",
    "results/throughput/frame_model_before_after.md":
        f"{_THROUGHPUT}: the frame model's update, before and after",
    "results/throughput/minatar_cartpole.md": f"{_THROUGHPUT}: MinAtar and CartPole",
    "results/throughput/minatar_model_fit.md":
        f"{_THROUGHPUT}: the MinAtar model's fit inline and in the background",
    "results/throughput/minatar_model_fit_nchw.md":
        f"{_THROUGHPUT}: the MinAtar model's fit, before the grid model's layout change",
    "results/throughput/minatar_process.md":
        f"{_THROUGHPUT}: the MinAtar model's fit in a process",
    "results/throughput/mujoco.md": f"{_THROUGHPUT}: the MuJoCo presets",
    "results/throughput/mujoco_before_fused_model_step.md":
        f"{_THROUGHPUT}: the MuJoCo presets before the fused model step",
    "results/throughput/mujoco_eager.md": f"{_THROUGHPUT}: the MuJoCo presets without compile",
    "results/throughput/mujoco_model_fit.md":
        f"{_THROUGHPUT}: the MuJoCo model's fit inline and in the background",
    "results/throughput/mujoco_process.md":
        f"{_THROUGHPUT}: the MuJoCo model's fit in a process",
    "results/throughput/mujoco_process_quiet.md":
        f"{_THROUGHPUT}: the MuJoCo model's fit in a process, a quiet machine",
    "results/throughput/wrapper_overhead.md": f"{_THROUGHPUT}: the wrapper's overhead",
    # pome report
    "results/evidence2/report/minatar/report.md":
        "Report: MinAtar, minatar-decay beside the MinAtar study's six variants",
    "results/evidence2/report/minatar-control/report.md":
        "Report: MinAtar on one machine, minatar-decay and the control",
    "results/evidence2/report/mujoco-falls/report.md":
        "Report: MuJoCo, Hopper and Walker2d, with the clean critic",
    "results/evidence2/report/mujoco-three-tasks/report.md":
        "Report: MuJoCo, the paper's two variants on three tasks",
    "results/minatar/report.md": "Report: MinAtar, PPO against POME, 3 seeds",
    "results/minatar_after/report.md": "Report: MinAtar, POME with the paper's model objective",
    "results/minatar_study/report/report.md": "Report: the MinAtar study's six variants",
    "results/mujoco/report/report.md": "Report: MuJoCo, 1M steps, value loss 2× ppo2's",
}

_REPORT_HEADING = re.compile(r"\A# Sweep report: (?P<runs>[^\n]*)\n")


def on_page_markdown(markdown: str, page, config, files) -> str:
    title = TITLES.get(page.file.src_uri)
    if title is None:
        return markdown
    report = _REPORT_HEADING.match(markdown)
    if report is not None:
        runs = ", ".join(f"`{path.strip()}`" for path in report["runs"].split(","))
        return f"# {title}\n\nMade by `pome report` from {runs}.\n" + markdown[report.end():]
    page.meta["title"] = title
    return markdown
