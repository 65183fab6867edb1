"""``pome sweep``: a grid of ``pome run`` runs (presets × envs × seeds) as Ray tasks.

A sweep directory ``DIR`` holds one ordinary run directory per run, at the run's key
``<preset>/<env>/seed<k>`` (:func:`pome_cli.runs.layout.sweep_run_key`; a config file given
to ``--presets`` is named by its stem); ``sweep.json``, the plan and each run's state and
attempts; ``logs/<key>.log``, the output of every attempt of a run; and ``.sweep.lock``,
held while a ``pome sweep`` drives the directory. Each Ray task runs one attempt as a
subprocess ``python -m pome_cli run ...`` (or ``run --resume DIR``), so signals, torch
threads and crashes stay inside that run. Running the same command again skips the finished
runs, resumes the interrupted ones and reruns the failed ones.

The modules, from the bottom up: ``plan`` (the plan and its runs), ``state`` (``sweep.json``)
and ``lock``, ``outcome`` (how an attempt ended, and whether to retry it), ``worker`` (one
attempt, as a Ray task), ``jobs`` (each run's commands), ``ray_backend``, ``options``,
``estimate`` (the summary and ``--dry-run``), ``progress`` (the display) and ``driver``
(``pome sweep`` itself). None imports torch or Ray, or loads libc, when it is imported: Ray
workers import ``worker`` to run an attempt, and ``--dry-run`` works without Ray.
"""

from __future__ import annotations
