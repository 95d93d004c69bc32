"""One background thread that reads the next frame (and runs its odometry) ahead of the loop.

:class:`Prefetcher` runs tasks one at a time, in the order they were submitted, on a single
worker thread; the SLAM loop (:meth:`sgtool.slam.pipeline.SlamPipeline.run`) keeps at most a
frame's worth of them in flight:

- ``("frame", i + 1)`` and ``("odometry_images", i + 1)``: the next frame read, decoded,
  undistorted and resized (the SLAM frame and, with ``tracking.odometry_downscale``, the
  odometry-size images), submitted as soon as frame ``i`` is taken;
- ``("odometry", key)``: frame ``i + 1``'s ``previous`` odometry, submitted once frame ``i``'s
  pose is known (before it is mapped) with the reference frame and initial guess the
  sequential loop would use for frame ``i + 1`` if nothing moved a pose in between. The key
  holds those inputs (:class:`OdometryKey`); when frame ``i + 1`` is processed the loop takes
  the result only under the key of the inputs it computes itself at that moment, so when a
  loop closure or bundle adjustment moved the poses after the speculation (or frame ``i``'s
  outcome changed the reference) the key differs and the odometry is run again in place.

Why a thread suffices: ``cv2.imdecode`` / ``cv2.remap`` / ``cv2.resize`` and Open3D's
``rgbd_odometry_multi_scale`` release the GIL (docs/slam.md, "Read-ahead"), so the worker
runs on the second core while the main thread maps. Every read of the sequence goes through
the worker while it runs (:meth:`Prefetcher.call`), so readers with state (``.mkv``, ``.sens``,
ROS bags) are never used from two threads at once.

Determinism: a task computes exactly what the sequential code computes from the same inputs
(the odometry is single-threaded, :func:`sgtool.slam.odometry.rgbd_odometry`); nothing the
worker does depends on timing, so a run with read-ahead writes the same bytes as one without.
Errors: a task's exception is raised where its result is taken, i.e. when the loop reaches
the frame it belongs to, exactly as the sequential read would raise it.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Hashable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

log = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass(frozen=True)
class OdometryKey:
    """The inputs that decide one ``previous`` odometry (images follow from the indices)."""

    frame: int  # processed frame whose pose is estimated (the odometry's source)
    reference: int  # processed frame it is taken against (the target)
    method: str  # tracking.odometry_method entry
    init: bytes  # [4, 4] float64 source-to-target initial guess, its exact bytes

    @classmethod
    def of(cls, frame: int, reference: int, method: str, init: np.ndarray) -> OdometryKey:
        return cls(int(frame), int(reference), str(method), np.asarray(init, np.float64).tobytes())


class Prefetcher:
    """A single worker thread with keyed results (see the module docstring).

    ``submit(key, fn, *args)`` queues ``fn(*args)``; ``take(key)`` hands its future over once
    (None when nothing was submitted under ``key``); ``call(fn, *args)`` runs ``fn`` on the
    worker after everything queued and waits for it; ``close()`` drops what has not started and
    waits for the running task.
    """

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sgtool-prefetch")
        self._futures: dict[Hashable, Future] = {}
        self._worker: threading.Thread | None = None
        self._pool.submit(self._remember_worker).result()

    def _remember_worker(self) -> None:
        self._worker = threading.current_thread()

    def submit(self, key: Hashable, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)`` under ``key`` (a result still held under ``key`` is dropped)."""
        self.discard(key)
        self._futures[key] = self._pool.submit(fn, *args)

    def take(self, key: Hashable) -> Future | None:
        """The future submitted under ``key``, removed from the prefetcher; None if none."""
        return self._futures.pop(key, None)

    def peek(self, key: Hashable) -> Future | None:
        """The future submitted under ``key``, left in place; None if none."""
        return self._futures.get(key)

    def discard(self, key: Hashable) -> None:
        """Forget ``key``'s task (cancelled when it has not started)."""
        fut = self._futures.pop(key, None)
        if fut is not None:
            fut.cancel()

    def discard_where(self, test: Callable[[Hashable], bool]) -> None:
        """Forget every task whose key passes ``test``."""
        for key in [k for k in self._futures if test(k)]:
            self.discard(key)

    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on the worker (after the queued tasks), its result or its exception."""
        if threading.current_thread() is self._worker:
            return fn(*args)
        return self._pool.submit(fn, *args).result()

    def close(self) -> None:
        """Cancel the tasks that have not started and wait for the running one."""
        for fut in self._futures.values():
            fut.cancel()
        self._futures.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)
