"""The Ray side of `sgtool batch`: connect, one task per sequence, wait, report progress.

Without an address a private local Ray instance is started with this machine's cores (never
attaching to another one on the same machine) and shut down at the end. With ``address``
(``auto``, ``HOST:PORT`` or ``ray://HOST:PORT``) the driver attaches to an existing cluster,
whose workers must have sgtool installed (or get it through a job's ``runtime_env``) and see
the sequences and the output folder at the same paths. A Ray instance already initialised by
the caller is used as it is and left running.

Each task reserves ``num_cpus`` (and ``num_gpus``) and runs :func:`sgtool.batch.job.run_job`;
a small actor (0 CPUs) collects which task is in which phase for the progress display.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from sgtool.batch.job import FAILED, JobResult
from sgtool.batch.plan import JobSpec
from sgtool.errors import SgtoolError

log = logging.getLogger(__name__)

RAY_MISSING = (
    "sgtool batch needs Ray, an optional extra: pip install 'sgtool[ray]' (or: pip install ray)"
)
#: object store of a local instance: the tasks return small results only
LOCAL_OBJECT_STORE_BYTES = 200 * 1024**2
#: seconds between progress polls while tasks run
POLL_S = 0.5
#: retries of a task whose worker died (node lost, OOM kill); it resumes from its checkpoint
MAX_RETRIES = 2


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast (one line) when ``HOST:PORT`` / ``ray://HOST:PORT`` takes no TCP connection;
    Ray itself retries for minutes. ``auto`` is left to Ray."""
    import socket

    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if address == "auto" or not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise SgtoolError(
            f"could not reach the Ray cluster at {address} ({exc.strerror or exc}); start one "
            "with `ray start --head` or check the address"
        ) from exc


class RayMissingError(SgtoolError):
    """Ray is not installed."""


def import_ray(local: bool = False):
    """``import ray`` with usage statistics off, or a one-line :class:`RayMissingError`.

    ``local``: only a private local instance will be used, so Ray is told to stay on the
    loopback address (as it does on macOS and Windows) instead of this machine's network IP.
    Both settings only take effect if ray is not imported yet; the user's environment wins.
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if local:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError as exc:
        raise RayMissingError(RAY_MISSING) from exc
    return ray


@dataclass
class Connection:
    """An attached Ray instance; ``owned`` when this process started it (and shuts it down)."""

    ray: Any
    owned: bool
    cpus: float  # CPUs in the cluster when attached

    def close(self) -> None:
        if self.owned:
            self.ray.shutdown()


def connect(address: str | None = None, num_cpus: int | None = None) -> Connection:
    """Attach to Ray: the caller's instance, ``address``, or a new local one.

    Args:
        address: None for a private local instance; ``auto`` (the cluster of ``ray start`` on
            this machine, or ``$RAY_ADDRESS``), ``HOST:PORT`` or ``ray://HOST:PORT``.
        num_cpus: CPUs of a local instance (default: this machine's cores).
    """
    ray = import_ray(local=address is None)
    if ray.is_initialized():
        return Connection(ray, False, ray.cluster_resources().get("CPU", 0.0))
    common = {"logging_level": logging.WARNING, "log_to_driver": False}
    try:
        if address is None:
            ray.init(
                address="local",
                num_cpus=num_cpus or os.cpu_count() or 1,
                include_dashboard=False,
                object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                **common,
            )
        else:
            _check_reachable(address)
            ray.init(address=address, **common)
    except ImportError as exc:  # ray:// needs the client's grpc
        raise SgtoolError(
            f"--address {address} needs Ray's client extra ({exc}); pip install 'ray[client]'"
        ) from exc
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = "a local Ray instance" if address is None else f"the Ray cluster at {address}"
        hint = "" if address is None else "; start one with `ray start --head` or check the address"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SgtoolError(f"could not start or reach {where} ({first}){hint}") from exc
    return Connection(ray, True, ray.cluster_resources().get("CPU", 0.0))


class _Board:
    """Ray actor: which run is in which phase (slam, eval, an export), for the display."""

    def __init__(self) -> None:
        self.phases: dict[str, str] = {}

    def report(self, name: str, phase: str) -> None:
        if phase:
            self.phases[name] = phase
        else:
            self.phases.pop(name, None)

    def snapshot(self) -> dict[str, str]:
        return dict(self.phases)


def _task(spec: JobSpec, board) -> JobResult:
    """Body of one Ray task (runs on a worker; imports sgtool there)."""
    from sgtool.batch.job import run_job

    return run_job(spec, report=lambda name, phase: board.report.remote(name, phase))


def run_jobs(
    conn: Connection,
    specs: Sequence[JobSpec],
    *,
    gpus_per_run: float = 0.0,
    on_result: Callable[[JobSpec, JobResult], None] | None = None,
    on_poll: Callable[[dict[str, str]], None] | None = None,
) -> list[JobResult]:
    """Run every spec as one Ray task; results in the order of ``specs``.

    A task that dies (worker crash, cancelled) comes back as a failed result with a one-line
    error. ``on_result(spec, result)`` is called as each finishes, ``on_poll(phases)`` about
    every ``POLL_S`` seconds with ``{run name: phase}`` of the running tasks.
    On KeyboardInterrupt the tasks are cancelled (slam checkpoints its last frame) and the
    interrupt propagates.
    """
    ray = conn.ray
    if not specs:
        return []
    cpus = max(spec.cpus for spec in specs)
    if conn.owned and cpus > conn.cpus:  # a cluster may autoscale: only the local one is fixed
        raise SgtoolError(
            f"--cpus-per-run {cpus} is more than the {conn.cpus:g} CPUs of the local Ray "
            "instance; lower it or raise --local-cpus (no task could ever start)"
        )
    board = ray.remote(num_cpus=0)(_Board).remote()
    remote = ray.remote(_task)
    pending = {
        remote.options(
            num_cpus=spec.cpus, num_gpus=gpus_per_run, max_retries=MAX_RETRIES, name=spec.name
        ).remote(spec, board): i
        for i, spec in enumerate(specs)
    }
    results: list[JobResult | None] = [None] * len(specs)
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a crashed task fails alone
                    from sgtool.batch.job import one_line

                    res = JobResult(specs[i].name, FAILED, error=f"ray: {one_line(exc)}")
                results[i] = res
                if on_result is not None:
                    on_result(specs[i], res)
            if on_poll is not None and pending:
                try:
                    on_poll(ray.get(board.snapshot.remote(), timeout=5))
                except Exception:  # noqa: BLE001 - the display is best effort
                    log.debug("progress poll failed", exc_info=True)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref)
        ray.wait(list(pending), num_returns=len(pending), timeout=30)
        raise
    finally:
        try:
            ray.kill(board)
        except Exception:  # noqa: BLE001 - the cluster may already be gone (Ctrl-C)
            log.debug("could not stop the progress actor", exc_info=True)
    return [r for r in results if r is not None]
