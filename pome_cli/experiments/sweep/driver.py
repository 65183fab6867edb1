"""The sweep's driver: ``pome sweep`` itself (:func:`run_sweep`) and the loop that keeps runs
in flight as Ray tasks (:class:`SweepDriver`).

The driver validates the plan, takes the directory's lock, reconciles ``sweep.json`` with the
run directories, and submits one :func:`~pome_cli.experiments.sweep.worker.execute_run` task
per run that is not finished, at most as many at a time as fit. A run whose attempt dies (see
:func:`~pome_cli.experiments.sweep.outcome.should_retry`) is submitted again, up to
``--max-retries`` times, and resumes from its ``latest.pt``. A run is finished when it has
its ``final.pt`` (:func:`~pome_cli.experiments.sweep.outcome.settle`: the rule of the next
sweep and of ``pome report``), even if its process then exited non-zero or died; such a run
is neither retried nor failed, and gets a warning. SIGINT or SIGTERM stops the runs in
flight (each writes ``latest.pt``) and exits 130 or 143; otherwise the exit code is 0 when
every run finished (warnings or not) and 1 when some failed.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pome_cli.experiments.sweep.estimate import (
    count,
    dry_run,
    finished_count,
    steps_done,
    steps_left,
    summary_line,
)
from pome_cli.experiments.sweep.jobs import build_jobs
from pome_cli.experiments.sweep.lock import sweep_lock
from pome_cli.experiments.sweep.options import SweepOptions, check_options
from pome_cli.experiments.sweep.outcome import classify_ray_error, settle, should_retry
from pome_cli.experiments.sweep.plan import RunSpec, build_plan
from pome_cli.experiments.sweep.progress import SweepProgress, SweepRate
from pome_cli.experiments.sweep.ray_backend import (
    check_reachable,
    concurrency,
    import_ray,
    ray_session,
)
from pome_cli.experiments.sweep.state import SweepRecord, now, record_attempt
from pome_cli.experiments.sweep.worker import STOP_WAIT, execute_run
from pome_cli.runs.formatting import duration, integer
from pome_cli.runs.layout import RunLayout
from pome_cli.runs.run_state import run_progress


class SweepDriver:
    """Keeps up to ``max_concurrent`` runs in flight as Ray tasks and records their states.

    Each poll reads the steps of the runs in flight from their ``metrics.csv`` and shows the
    sweep's aggregate rate (``rate``, a :class:`~.progress.SweepRate`) and ETA.

    ``tries`` counts each run's attempts in this invocation: a run whose attempt dies is
    submitted again while it has had at most ``max_retries`` + 1 of them.
    """

    SAVE_EVERY = 15.0

    def __init__(self, record: SweepRecord, specs: list[RunSpec], jobs: dict[str, dict],
                 submit: Callable[[dict[str, Any]], Any], ray: Any, max_concurrent: int,
                 progress: SweepProgress, max_retries: int = 0,
                 rate: SweepRate | None = None) -> None:
        self.record = record
        self.specs = specs
        self.jobs = jobs
        self.submit = submit
        self.ray = ray
        self.max_concurrent = max_concurrent
        self.progress = progress
        self.max_retries = max_retries
        self.rate = rate if rate is not None else SweepRate()
        self.inflight: dict[Any, str] = {}
        self.tries: dict[str, int] = {}
        self._last_save = 0.0

    def run(self) -> None:
        """Runs every run that is not finished; returns when none is left in flight."""
        queue = [s.key for s in self.specs if self.record.runs[s.key]["state"] != "finished"]
        while queue or self.inflight:
            while queue and len(self.inflight) < self.max_concurrent:
                self._start(queue.pop(0))
            refs = list(self.inflight)
            if not refs:
                continue
            ready, rest = self.ray.wait(refs, num_returns=1, timeout=1.0)
            if ready and rest:
                more, _ = self.ray.wait(rest, num_returns=len(rest), timeout=0)
                ready += more
            for ref in ready:
                self._finish(self.inflight.pop(ref), ref)
            self.poll()

    def _start(self, key: str, previous: str | None = None) -> None:
        """Submits an attempt at run ``key``; ``previous``: why the one before it ended."""
        entry = self.record.runs[key]
        layout = RunLayout(self.record.out / key)
        if layout.is_finished():
            entry.update(state="finished", error=None, steps=run_progress(layout.root)[0])
            return
        attempt = self.tries[key] = self.tries.get(key, 0) + 1
        entry.update(state="running", started=now(), ended=None,
                     attempts=int(entry.get("attempts") or 0) + 1,
                     action="resume" if layout.is_run_dir() else "new")
        job = {**self.jobs[key], "attempt": attempt, "attempts": self.max_retries + 1,
               "previous": previous}
        self.inflight[self.submit(job)] = key
        if previous is None:
            self.progress.event(f"start  {key} ({entry['action']})")
        self.record.save()

    def _outcome(self, key: str, ref: Any) -> dict[str, Any]:
        """What the attempt's task returned, or what its Ray error says."""
        try:
            return self.ray.get(ref)
        except Exception as exc:  # Ray errors: the worker or node died, the task was cancelled
            state, error = classify_ray_error(exc)
            return {"state": state, "error": error, "returncode": None,
                    "steps": run_progress(self.record.out / key)[0], "sps": None}

    def _finish(self, key: str, ref: Any) -> None:
        entry = self.record.runs[key]
        result = settle(self._outcome(key, ref), RunLayout(self.record.out / key).is_finished())
        if result.get("action") == "skip":  # finished before the task started: no attempt
            entry["attempts"] = max(0, int(entry["attempts"]) - 1)
        else:
            record_attempt(entry, result)
        entry.update(error=result.get("error"), ended=now(),
                     steps=result.get("steps", entry["steps"]))
        if result.get("sps"):
            entry["sps"] = result["sps"]
        if self._retry(key, result):
            return
        entry["state"] = result["state"]
        if entry["state"] == "finished":  # the error, if any, stays in the history
            entry.update(error=None, warning=result["warning"])
        self.record.save()
        steps = f"{integer(entry['steps'])}/{integer(entry['total_steps'])} steps"
        if entry["state"] == "finished":
            self.progress.event(f"done   {key} ({steps}, {result.get('wall_s', 0):.1f}s)")
            if entry["warning"]:
                self.progress.event(f"warning: {key} {entry['warning']}")
        elif entry["state"] == "interrupted":
            self.progress.event(f"stopped {key} at {steps}")
        else:
            after = f" after {self.tries[key]} attempts" if self.tries.get(key, 1) > 1 else ""
            self.progress.event(f"FAILED {key} at {steps}{after}: {entry['error']}")

    def _retry(self, key: str, result: dict[str, Any]) -> bool:
        """Submits run ``key`` again if its attempt died and it has retries left."""
        attempt = self.tries.get(key, 0)
        layout = RunLayout(self.record.out / key)
        if (attempt > self.max_retries or layout.is_finished()
                or not should_retry(result["state"], result.get("returncode"))):
            return False
        if layout.latest.is_file():
            how = "resumes from latest.pt"
        elif layout.is_run_dir():
            how = "restarts it (no checkpoint yet)"
        else:
            how = "starts it anew"
        steps = integer(self.record.runs[key]["steps"])
        self.progress.event(f"retry  {key}: attempt {attempt} of {self.max_retries + 1} ended "
                            f"at {steps} steps ({result['error']}); attempt {attempt + 1} {how}")
        self._start(key, previous=result["error"])
        return True

    def poll(self, force: bool = False) -> None:
        """Reads the progress of the runs in flight, updates the display, saves now and then."""
        for key in self.inflight.values():
            self.record.runs[key]["steps"] = run_progress(self.record.out / key)[0]
        sps = self.rate.update(steps_done(self.record))
        eta = steps_left(self.record) / sps if sps else None
        self.progress.update(self.record.counts(), sps, eta, force=force)
        if time.monotonic() - self._last_save >= self.SAVE_EVERY:
            self._last_save = time.monotonic()
            self.record.save()

    def stop(self, timeout: float = STOP_WAIT + 10.0) -> None:
        """Stops the runs in flight (each writes latest.pt) and records them as stopped.

        Two requests, either enough: each run's stop file is written (its task polls for it)
        and its task is cancelled (``ray.cancel``). Then it waits up to ``timeout`` s for the
        tasks to end, since Ray kills a worker's processes once the driver is gone.
        """
        refs = list(self.inflight)
        stop_files = [Path(self.jobs[key]["stop_file"]) for key in self.inflight.values()
                      if self.jobs[key].get("stop_file")]
        for path in stop_files:
            with contextlib.suppress(OSError):
                path.parent.mkdir(parents=True, exist_ok=True)
                path.touch()
        for ref in refs:
            with contextlib.suppress(Exception):
                self.ray.cancel(ref)
        with contextlib.suppress(Exception):
            self.ray.wait(refs, num_returns=len(refs), timeout=timeout)
        for path in stop_files:
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
        for ref in refs:
            key = self.inflight.pop(ref)
            entry = self.record.runs[key]
            layout = RunLayout(self.record.out / key)
            done = layout.is_finished()
            outcome = {"state": "finished" if done else "interrupted",
                       "error": None if done else "stopped", "returncode": None,
                       "steps": run_progress(layout.root)[0]}
            record_attempt(entry, outcome)
            entry.update(state=outcome["state"], ended=now(), steps=outcome["steps"],
                         error=outcome["error"], warning=None)
        self.record.save()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[list[int]]:
    """SIGTERM raises KeyboardInterrupt in the driver, too; yields [the signal seen]."""
    seen = [int(signal.SIGINT)]
    if threading.current_thread() is not threading.main_thread():
        yield seen
        return

    def handler(signum: int, frame: Any) -> None:
        seen[0] = signum
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield seen
    finally:
        signal.signal(signal.SIGTERM, old)


def run_sweep(
    presets: list[str],
    envs: list[str],
    seeds: list[int],
    total_timesteps: int | None,
    overrides: list[str],
    opts: SweepOptions,
    *,
    dry: bool = False,
) -> int:
    """``pome sweep``: validates, then runs (or, ``dry``, describes) the plan.

    Returns 0 when every run is finished, 1 when some failed, 130/143 when interrupted.
    """
    check_options(opts)
    plan, specs = build_plan(presets, envs, seeds, total_timesteps, overrides)
    out = opts.out.expanduser().resolve()
    opts.out = out
    if dry:
        print(dry_run(SweepRecord.open(out, plan, specs), specs, opts))
        return 0
    import_ray()
    SweepRecord.open(out, plan, specs)  # a different plan fails before anything is written
    if opts.address is not None:
        check_reachable(opts.address)
    with sweep_lock(out):
        record = SweepRecord.open(out, plan, specs)
        print(summary_line(record, specs), flush=True)
        if all(r["state"] == "finished" for r in record.runs.values()):
            record.save()
            print(f"all {len(specs)} runs are finished; nothing to start. "
                  f"Report: pome report {out}")
            return 0
        jobs = build_jobs(out, specs, overrides, total_timesteps, opts.cpus_per_run,
                          opts.gpus_per_run)
        return _drive(record, specs, jobs, opts)


def _drive(record: SweepRecord, specs: list[RunSpec], jobs: dict[str, dict],
           opts: SweepOptions) -> int:
    """Connects to Ray and runs the plan's runs to the end (or to an interruption)."""
    ray = import_ray()
    with ray_session(opts.address) as where:
        slots = concurrency(ray, opts.cpus_per_run, opts.gpus_per_run, opts.max_concurrent)
        resources = ray.cluster_resources()
        print(f"Ray: {where} ({count(resources.get('CPU', 0), 'CPU')}, "
              f"{count(resources.get('GPU', 0), 'GPU')}); up to "
              f"{count(slots, 'run')} at a time, {count(opts.cpus_per_run, 'CPU')} and "
              f"{count(opts.gpus_per_run, 'GPU')} each; a run that dies is retried up to "
              f"{count(opts.max_retries, 'time')}", flush=True)
        remote = ray.remote(execute_run).options(
            num_cpus=opts.cpus_per_run, num_gpus=opts.gpus_per_run, max_retries=0
        )
        record.save()
        with SweepProgress(len(specs)) as progress, sigterm_as_interrupt() as seen:
            driver = SweepDriver(record, specs, jobs, remote.remote, ray, slots, progress,
                                 opts.max_retries)
            started = time.monotonic()
            try:
                driver.run()
            except KeyboardInterrupt:
                progress.event("stopping the runs in flight (each writes latest.pt)...")
                driver.stop()
                print(f"interrupted: rerun the same command to continue the sweep in "
                      f"{record.out}", file=sys.stderr)
                return 128 + seen[0]
            driver.poll(force=True)
    return final_report(record, time.monotonic() - started, driver.tries)


def final_report(record: SweepRecord, elapsed: float, tries: dict[str, int]) -> int:
    """Prints what became of the runs, each failed one with its last error and each finished
    one with a warning; the exit code (a warning does not make it 1)."""
    c = record.counts()
    print(f"sweep {record.out}: {finished_count(record)}, {c['failed']} failed, "
          f"{c['pending'] + c['interrupted']} left ({duration(elapsed)})")
    for key, warning in record.warnings().items():
        print(f"  warning: {key} {warning} (log: {record.log(key)})")
    failed = [(k, r) for k, r in record.runs.items() if r["state"] == "failed"]
    for key, entry in failed:
        attempts = tries.get(key, 1)
        after = f"after {attempts} attempts; " if attempts > 1 else ""
        print(f"  failed: {key}: {entry['error']} ({after}log: {record.log(key)})")
    if failed:
        print("rerun the same command to retry the failed runs")
        return 1
    print(f"report: pome report {record.out}")
    return 0
