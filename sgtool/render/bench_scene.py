"""Seeded synthetic scenes for renderer benchmarks and backend-vs-backend tests, and the
timing / memory measurement behind ``sgtool bench render``.

Gaussians fill the camera frustum between ``depth_range`` metres, with screen-space standard
deviations uniform in ``sigma_px`` pixels (the default bench scene: 0.5-2.5 px), random colours,
opacities in [0.2, 1] and standard-normal features. The pose is a fixed, non-trivial w2c so
the pose path is exercised. Same arguments -> same tensors, on any device.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import math
import statistics
import threading
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import c2w_to_w2c, pose_from_quaternion_translation


@dataclass
class BenchScene:
    """Render inputs in :func:`sgtool.render.render`'s order. N Gaussians, F features."""

    means: Tensor  # [N, 3] world, metres
    radii: Tensor  # [N] metres
    rgb: Tensor  # [N, 3] in [0, 1]
    opacity: Tensor  # [N] in [0.2, 1]
    features: Tensor  # [N, F]
    camera: Camera
    w2c: Tensor  # [4, 4]

    def inputs(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Camera, Tensor]:
        return (
            self.means,
            self.radii,
            self.rgb,
            self.opacity,
            self.features,
            self.camera,
            self.w2c,
        )

    def requires_grad_(self) -> BenchScene:
        """Make every tensor input a leaf that requires grad (returns self)."""
        for t in (self.means, self.radii, self.rgb, self.opacity, self.features, self.w2c):
            t.requires_grad_(True)
        return self


def make_bench_scene(
    width: int = 160,
    height: int = 120,
    gaussians: int = 20_000,
    features: int = 16,
    *,
    seed: int = 0,
    sigma_px: tuple[float, float] = (0.5, 2.5),
    depth_range: tuple[float, float] = (1.0, 5.0),
    margin_px: float = 4.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> BenchScene:
    """Build the seeded benchmark scene (defaults = ``sgtool bench render``'s default scene).

    Args:
        width, height: image size in pixels; fx = fy = 0.8 * width, principal point at the centre.
        gaussians: N.
        features: F (0 allowed).
        seed: torch generator seed.
        sigma_px: range of on-screen standard deviations in pixels (f r / d).
        depth_range: camera-depth range in metres.
        margin_px: centres are drawn up to this far outside the image, so some straddle the border.
    """
    gen = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    cam = Camera(width, height, f, f, (width - 1) / 2, (height - 1) / 2)
    n = gaussians

    def rand(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=gen, dtype=torch.float64)

    z = depth_range[0] + (depth_range[1] - depth_range[0]) * rand(n)
    u = -margin_px + (width - 1 + 2 * margin_px) * rand(n)
    v = -margin_px + (height - 1 + 2 * margin_px) * rand(n)
    p_cam = torch.stack([(u - cam.cx) * z / f, (v - cam.cy) * z / f, z], 1)
    radii = (sigma_px[0] + (sigma_px[1] - sigma_px[0]) * rand(n)) * z / f
    rgb = rand(n, 3)
    opacity = 0.2 + 0.8 * rand(n)
    feats = torch.randn(n, features, generator=gen, dtype=torch.float64)
    # fixed camera pose: a small rotation about an oblique axis and an offset
    half = 0.5 * 0.3
    axis = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
    axis = axis / axis.norm()
    q = torch.cat([torch.tensor([math.cos(half)], dtype=torch.float64), math.sin(half) * axis])
    c2w = pose_from_quaternion_translation(q, torch.tensor([0.5, -0.2, 1.0], dtype=torch.float64))
    means = p_cam @ c2w[:3, :3].T + c2w[:3, 3]
    w2c = c2w_to_w2c(c2w)

    def cast(t: Tensor) -> Tensor:
        return t.to(device=device, dtype=dtype).contiguous()

    return BenchScene(
        cast(means), cast(radii), cast(rgb), cast(opacity), cast(feats), cam, cast(w2c)
    )


def random_test_scene(
    n: int,
    width: int,
    height: int,
    features: int = 4,
    *,
    seed: int = 0,
    sigma_px: tuple[float, float] = (0.4, 4.0),
    opacity: tuple[float, float] = (0.05, 1.0),
    margin_px: float = 6.0,
    behind: float = 0.05,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> BenchScene:
    """A small, harder scene for backend-vs-backend tests.

    Compared with :func:`make_bench_scene`: fx != fy and the principal point is off-centre,
    centres lie up to ``margin_px`` outside the image (many straddle the border), a fraction
    ``behind`` of the Gaussians sits behind the camera, sigmas are wider, and opacities span
    ``opacity`` (some below the 1/255 cut, many near the 0.99 clamp).
    """
    gen = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=gen, dtype=torch.float64)

    cam = Camera(width, height, 0.9 * width, 0.95 * width, width / 2 - 0.3, height / 2 + 0.2)
    z = 0.5 + 4.0 * rand(n)
    z[: int(round(behind * n))] *= -1.0
    u = -margin_px + (width - 1 + 2 * margin_px) * rand(n)
    v = -margin_px + (height - 1 + 2 * margin_px) * rand(n)
    p_cam = torch.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], 1)
    radii = (sigma_px[0] + (sigma_px[1] - sigma_px[0]) * rand(n)) * z.abs() / cam.fx
    rgb = rand(n, 3)
    opa = opacity[0] + (opacity[1] - opacity[0]) * rand(n)
    feats = torch.randn(n, features, generator=gen, dtype=torch.float64)
    q = torch.tensor([math.cos(0.1), math.sin(0.1), 0.0, 0.0], dtype=torch.float64)
    c2w = pose_from_quaternion_translation(q, torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))
    means = p_cam @ c2w[:3, :3].T + c2w[:3, 3]

    def cast(t: Tensor) -> Tensor:
        return t.to(device=device, dtype=dtype).contiguous()

    return BenchScene(
        cast(means), cast(radii), cast(rgb), cast(opa), cast(feats), cam, cast(c2w_to_w2c(c2w))
    )


def _proc_status_kb(field: str) -> int | None:
    """A ``kB`` field of /proc/self/status (VmRSS, VmHWM), or None off Linux."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _release_free_memory() -> None:
    """Collect garbage and hand glibc's free heap pages back to the OS (best effort)."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) to the current RSS; False if not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        return False
    return True


class _RssSampler:
    """Fallback peak-RSS meter: a thread reading VmRSS every millisecond."""

    def __init__(self) -> None:
        self.peak_kb = _proc_status_kb("VmRSS") or 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.001):
            self.peak_kb = max(self.peak_kb, _proc_status_kb("VmRSS") or 0)

    def __enter__(self) -> _RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def bench_render(
    backend: str,
    scene: BenchScene,
    repeats: int = 5,
    min_seconds: float = 0.0,
    max_repeats: int = 1000,
) -> dict:
    """Time forward and backward of ``render`` on ``scene`` and measure the memory it adds.

    One warm-up run, then timed runs (medians reported): at least ``repeats``, and more until
    they add up to ``min_seconds`` (at most ``max_repeats``), so fast backends get enough runs
    for a stable median on a noisy machine. The backward pass is driven by fixed random
    upstream gradients on rgb, depth, silhouette and features.

    Memory (``peak_mb``), measured on one extra run after the timed ones:
      * CPU: garbage is collected and glibc's free heap returned to the OS (``malloc_trim``),
        the current RSS is the baseline, the kernel's peak-RSS mark is reset
        (``/proc/self/clear_refs`` = 5), then forward + backward run and
        ``peak_mb = VmHWM - baseline``. Where the reset is not allowed a 1 ms RSS-sampling
        thread is used instead (it can miss very short spikes).
      * CUDA: ``torch.cuda.max_memory_allocated`` minus the allocation before the run.

    Returns:
        {"backend", "device", "width", "height", "gaussians", "features", "channels",
        "forward_ms", "backward_ms", "total_ms", "cpu_ms", "peak_mb", "repeats", "threads",
        "simd"};
        ``cpu_ms`` is the median process CPU time (all threads) of one forward + backward,
        a useful cross-check of wall-clock times on a shared machine; ``simd`` is the native
        kernel's forward instruction set (:func:`sgtool.render.native.simd`), else None.
    """
    from sgtool.render import render  # the public entry point, as users call it

    cam = scene.camera
    device = scene.means.device
    scene.requires_grad_()
    gen = torch.Generator().manual_seed(1234)
    F = scene.features.shape[1]  # noqa: N806
    shapes = [(cam.height, cam.width, 3), (cam.height, cam.width), (cam.height, cam.width),
              (cam.height, cam.width, F)]  # fmt: skip
    upstream = [torch.randn(s, generator=gen).to(device, scene.means.dtype) for s in shapes]

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def clear_grads() -> None:
        for t in (scene.means, scene.radii, scene.rgb, scene.opacity, scene.features, scene.w2c):
            t.grad = None

    def once() -> tuple[float, float, float]:
        clear_grads()
        sync()
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = render(*scene.inputs(), backend=backend)
        sync()
        t1 = time.perf_counter()
        torch.autograd.backward([out.rgb, out.depth, out.silhouette, out.features], upstream)
        sync()
        t2 = time.perf_counter()
        return t1 - t0, t2 - t1, time.process_time() - c0

    once()  # warm-up: lazy imports, native kernel load, allocator
    times = [once() for _ in range(max(1, repeats))]
    while len(times) < max_repeats and sum(t[0] + t[1] for t in times) < min_seconds:
        times.append(once())
    fwd = statistics.median(t[0] for t in times)
    bwd = statistics.median(t[1] for t in times)
    cpu = statistics.median(t[2] for t in times)

    clear_grads()
    _release_free_memory()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        once()
        peak_mb = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    else:
        base_kb = _proc_status_kb("VmRSS") or 0
        if _reset_peak_rss():
            once()
            peak_kb = _proc_status_kb("VmHWM") or base_kb
        else:
            with _RssSampler() as sampler:
                once()
            peak_kb = sampler.peak_kb
        peak_mb = max(0, peak_kb - base_kb) / 1024
    return {
        "backend": backend,
        "device": str(device),
        "width": cam.width,
        "height": cam.height,
        "gaussians": int(scene.means.shape[0]),
        "features": F,
        "channels": 3 + F + 2,
        "forward_ms": round(1e3 * fwd, 2),
        "backward_ms": round(1e3 * bwd, 2),
        "total_ms": round(1e3 * (fwd + bwd), 2),
        "cpu_ms": round(1e3 * cpu, 2),
        "peak_mb": round(peak_mb, 1),
        "repeats": len(times),
        "threads": torch.get_num_threads(),
        "simd": _native_simd() if backend == "native" else None,
    }


def _native_simd() -> str | None:
    from sgtool.render import native

    return native.simd()
