"""Ray, the sweep's backend: importing it (with an install hint), checking an ``--address``,
connecting (or starting a local instance), and how many runs fit the cluster.

Ray is imported only when a function here is called, never when this module is imported:
``pome sweep --dry-run`` and ``pome report`` work without it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections.abc import Iterator
from typing import Any

from pome_cli.experiments.sweep.outcome import last_error_line
from pome_cli.runs.errors import UserError

INSTALL_HINT = 'pip install -e ".[sweep]" (in the pome checkout)'
DEFAULT_RAY_CLIENT_PORT = 10001
DEFAULT_GCS_PORT = 6379


def import_ray() -> Any:
    """The ``ray`` module, or :class:`UserError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError(f"pome sweep needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def parse_address(address: str) -> tuple[str, int] | None:
    """``(host, port)`` to probe for a Ray address; ``None`` for ``auto``."""
    if address == "auto":
        return None
    rest, default = address, DEFAULT_GCS_PORT
    if rest.startswith("ray://"):
        rest, default = rest[len("ray://"):], DEFAULT_RAY_CLIENT_PORT
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, str(default)
    host = host.strip("[]")
    if not host or not port.isdigit():
        raise UserError(
            f"--address {address!r}: expected 'auto', HOST:PORT or ray://HOST:PORT"
        )
    return host, int(port)


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """A TCP connection to the address, so a dead one fails in seconds, not minutes."""
    target = parse_address(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=timeout):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise UserError(
            f"cannot reach the Ray cluster at {address} ({reason}); start one with "
            "'ray start --head', or leave out --address for a local Ray"
        ) from None


@contextlib.contextmanager
def ray_session(address: str | None) -> Iterator[str]:
    """Connects to Ray (a new local instance without ``address``); yields a description.

    A Ray already initialised in this process is used as it is and left running.
    """
    ray = import_ray()
    if ray.is_initialized():
        yield "the Ray instance of this process"
        return
    try:
        if address is None:
            ray.init(address="local", num_cpus=os.cpu_count() or 1, include_dashboard=False,
                     log_to_driver=False, logging_level=logging.WARNING)
            where = "a local Ray"
        else:
            check_reachable(address)
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
            where = f"the Ray cluster at {address}"
    except UserError:
        raise
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError, gRPC errors...
        target = address or "a local Ray"
        raise UserError(f"cannot start or reach {target}: {last_error_line(str(exc))}") from None
    try:
        yield where
    finally:
        ray.shutdown()


def concurrency(ray: Any, cpus_per_run: float, gpus_per_run: float,
                max_concurrent: int | None) -> int:
    """How many runs to keep in flight: what fits the cluster, at most ``max_concurrent``."""
    resources = ray.cluster_resources()
    slots = int(resources.get("CPU", 0) // cpus_per_run)
    if gpus_per_run > 0:
        slots = min(slots, int(resources.get("GPU", 0) // gpus_per_run))
    if slots < 1:
        raise UserError(
            f"no run fits the cluster: each needs {cpus_per_run:g} CPUs and {gpus_per_run:g} "
            f"GPUs, the cluster has {resources.get('CPU', 0):g} CPUs and "
            f"{resources.get('GPU', 0):g} GPUs"
        )
    return min(slots, max_concurrent) if max_concurrent else slots
