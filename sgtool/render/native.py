"""Native CPU backend: a multithreaded C++ tile rasterizer with forward and backward.

One C++ call (``render/native/rasterize.cpp``) does the whole render: the camera transform
and projection (the formulas of :mod:`sgtool.render.projection`, operation for operation, so
culling and pixel footprints are bitwise those of the oracles), culling, depth sort, tile
binning and compositing of rgb, features and depth (one channel matrix) plus the silhouette.
Its backward returns gradients for the means, radii, opacities, channels and the pose
(``w2c``); what it needs is kept in C between the two calls (a handle owned by the autograd
graph), so the backward neither re-sorts nor re-bins. The math contract is
:mod:`sgtool.render.types`, identical to :func:`sgtool.render.dense.render_dense`.

This module loads the compiled library with :mod:`ctypes` and wraps it in an autograd
function; compiling and caching it is :mod:`sgtool.render.native_build` (on first use, or by
``python -m sgtool.render.native --build``). ``import sgtool`` never compiles. If the build is
impossible, :func:`is_available` logs one warning and returns False and ``backend="auto"``
falls back to the reference. ``SGTOOL_NATIVE=0`` disables it.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import sys
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.render.native_build import build, flags, library_path
from sgtool.render.types import RenderOutput

__all__ = ["build", "is_available", "library_path", "render_native"]

log = logging.getLogger(__name__)

#: C ABI version the Python side expects (sg_abi_version() in rasterize.cpp)
ABI_VERSION = 8

_state: dict[str, object] = {"lib": None, "error": None, "warned": False}


def _bind(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    if lib.sg_abi_version() != ABI_VERSION:
        raise RuntimeError(f"{path} has ABI {lib.sg_abi_version()}, expected {ABI_VERSION}")
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    for suffix in ("f32", "f64"):
        fwd = getattr(lib, f"sg_forward_{suffix}")
        fwd.argtypes = [i64, i64, i64, i64] + [ptr] * 14 + [i64]
        fwd.restype = ctypes.c_int
        bwd = getattr(lib, f"sg_backward_{suffix}")
        bwd.argtypes = [ptr] * 11 + [i64]
        bwd.restype = ctypes.c_int
        release = getattr(lib, f"sg_release_{suffix}")
        release.argtypes = [ptr]
        release.restype = None
    lib.sg_simd.argtypes = []
    lib.sg_simd.restype = ctypes.c_int
    lib.sg_allow_avx512.argtypes = [ctypes.c_int]
    lib.sg_allow_avx512.restype = ctypes.c_int
    if os.environ.get("SGTOOL_NATIVE_AVX512", "1").strip().lower() in ("0", "off", "false", "no"):
        lib.sg_allow_avx512(0)
    return lib


def switched_off() -> bool:
    """True when the environment says ``SGTOOL_NATIVE=0`` (the torch reference renders)."""
    return os.environ.get("SGTOOL_NATIVE", "1").strip().lower() in ("0", "off", "false", "no")


def _library(build_if_missing: bool = True) -> ctypes.CDLL | None:
    if _state["lib"] is not None:
        return _state["lib"]  # type: ignore[return-value]
    if switched_off():
        return None
    if _state["error"] is not None:
        return None
    try:
        path = library_path()
        if not path.exists():
            if not build_if_missing:
                return None
            log.info("building the native renderer into %s (once)", path.parent)
            path = build()
        _state["lib"] = _bind(path)
    except (OSError, RuntimeError, AttributeError) as exc:
        _state["error"] = str(exc)
        if not _state["warned"]:
            _state["warned"] = True
            log.warning(
                "native renderer unavailable, using the torch reference backend "
                "(install a C++ compiler, then run `python -m sgtool.render.native --build`): %s",
                str(exc).splitlines()[0],
            )
        return None
    return _state["lib"]  # type: ignore[return-value]


_SIMD_NAMES = {0: "generic", 1: "avx2", 2: "avx512"}


def simd() -> str | None:
    """Instruction set of the float kernels: "avx512" (forward and backward by tile rows, on
    CPUs with AVX-512F), "avx2" or "generic"; None when the kernel is unavailable. Float64
    always runs the generic C++ path."""
    lib = _library()
    return None if lib is None else _SIMD_NAMES[lib.sg_simd()]


def allow_avx512(allow: bool) -> str | None:
    """Allow or forbid the AVX-512 kernels (used only where the CPU has AVX-512F; the
    environment variable ``SGTOOL_NATIVE_AVX512=0`` forbids them at load). They give bitwise
    the AVX2 results. Returns :func:`simd` afterwards."""
    lib = _library()
    return None if lib is None else _SIMD_NAMES[lib.sg_allow_avx512(int(bool(allow)))]


def is_available(build: bool = True) -> bool:
    """True when the kernel can be used (compiling it into the cache first if needed).

    Set ``build=False`` to only report an already-built kernel. Never raises.
    """
    return _library(build_if_missing=build) is not None


def _ptr(t: Tensor) -> int:
    return t.data_ptr()


def _check(rc: int, what: str) -> None:
    if rc == 2:
        raise MemoryError(f"native renderer: out of memory in {what}")
    if rc != 0:
        raise RuntimeError(f"native renderer: {what} failed (code {rc})")


class _Frame:
    """Owns the kernel's per-render state (packed Gaussians, tile bins, final transmittance and
    last contributor per pixel) between a forward and its backward; freed with the graph."""

    def __init__(self, lib: ctypes.CDLL, handle: int, suffix: str) -> None:
        self.handle = handle
        self._release = getattr(lib, f"sg_release_{suffix}")

    def __del__(self) -> None:
        if self.handle:
            self._release(self.handle)
            self.handle = 0


class _Render(torch.autograd.Function):
    """Transform, project, cull, sort, bin and composite -> (rgb, features, depth, silhouette,
    radii_px, visible); differentiable in means, radii, rgb, opacity, features and w2c."""

    @staticmethod
    def forward(ctx, means, radii, rgb, opacity, features, w2c, camera, near):  # type: ignore[override]
        lib = _library()
        if lib is None:
            raise RuntimeError(f"native renderer unavailable: {_state['error']}")
        means, radii, rgb, opacity, features, w2c = (
            t.contiguous() for t in (means, radii, rgb, opacity, features, w2c)
        )
        n, f = features.shape
        h, w = camera.height, camera.width
        dtype = means.dtype
        intrinsics = torch.tensor([camera.fx, camera.fy, camera.cx, camera.cy, near], dtype=dtype)
        out_rgb = means.new_empty((h, w, 3))
        out_feat = means.new_empty((h, w, f))
        out_depth = means.new_empty((h, w))
        out_sil = means.new_empty((h, w))
        radii_px = means.new_empty((n,))
        visible = torch.empty((n,), dtype=torch.bool)
        suffix = "f64" if dtype == torch.float64 else "f32"
        keep = any(ctx.needs_input_grad[:6])
        handle = ctypes.c_void_p(0)
        rc = getattr(lib, f"sg_forward_{suffix}")(
            n, f, h, w,
            _ptr(means), _ptr(radii), _ptr(rgb), _ptr(opacity), _ptr(features), _ptr(w2c),
            _ptr(intrinsics), _ptr(out_rgb), _ptr(out_feat), _ptr(out_depth), _ptr(out_sil),
            _ptr(radii_px), _ptr(visible),
            ctypes.byref(handle) if keep else None, torch.get_num_threads(),
        )  # fmt: skip
        _check(rc, "forward")
        ctx.frame = _Frame(lib, handle.value or 0, suffix) if keep else None
        ctx.shapes = (dtype, n, f)
        ctx.mark_non_differentiable(radii_px, visible)
        return out_rgb, out_feat, out_depth, out_sil, radii_px, visible

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb, g_feat, g_depth, g_sil, _g_radii_px, _g_visible):  # type: ignore[override]
        dtype, n, f = ctx.shapes
        g_rgb, g_feat, g_depth, g_sil = (
            g.to(dtype).contiguous() for g in (g_rgb, g_feat, g_depth, g_sil)
        )
        g_means = torch.empty((n, 3), dtype=dtype)
        g_radii = torch.empty((n,), dtype=dtype)
        g_rgb_in = torch.empty((n, 3), dtype=dtype)
        g_opacity = torch.empty((n,), dtype=dtype)
        g_feat_in = torch.empty((n, f), dtype=dtype)
        g_w2c = torch.empty((4, 4), dtype=dtype)
        lib = _library()
        fn = lib.sg_backward_f64 if dtype == torch.float64 else lib.sg_backward_f32
        rc = fn(
            ctx.frame.handle, _ptr(g_rgb), _ptr(g_feat), _ptr(g_depth), _ptr(g_sil),
            _ptr(g_means), _ptr(g_radii), _ptr(g_rgb_in), _ptr(g_opacity), _ptr(g_feat_in),
            _ptr(g_w2c), torch.get_num_threads(),
        )  # fmt: skip
        _check(rc, "backward")
        return g_means, g_radii, g_rgb_in, g_opacity, g_feat_in, g_w2c, None, None


def render_native(
    means: Tensor,  # [N, 3] world, metres
    radii: Tensor,  # [N] metres
    rgb: Tensor,  # [N, 3]
    opacity: Tensor,  # [N] in [0, 1]
    features: Tensor | None,  # [N, F]
    camera: Camera,
    w2c: Tensor,  # [4, 4] world-to-camera
    near: float = 0.01,
) -> RenderOutput:
    """Render with the C++ kernel; same arguments, results and gradients as
    :func:`sgtool.render.render` (CPU tensors, float32 or float64; other float dtypes are
    computed in float32 and cast back).

    Raises:
        ConfigError: inputs are not on the CPU.
        RuntimeError: the kernel is unavailable (check :func:`is_available` first).
    """
    if means.device.type != "cpu":
        raise ConfigError(
            f"the native renderer runs on CPU tensors, got {means.device}; "
            "use backend='gsplat' or 'reference' on CUDA"
        )
    dtype = means.dtype
    work = dtype if dtype in (torch.float32, torch.float64) else torch.float32
    if features is None:
        features = means.new_zeros((means.shape[0], 0))
    means, radii, rgb, opacity, features, w2c = (
        t.to(work) for t in (means, radii, rgb, opacity, features, w2c)
    )
    out_rgb, out_feat, out_depth, sil, radii_px, visible = _Render.apply(
        means, radii, rgb, opacity, features, w2c, camera, float(near)
    )
    if work != dtype:
        out_rgb, out_feat, out_depth, sil, radii_px = (
            t.to(dtype) for t in (out_rgb, out_feat, out_depth, sil, radii_px)
        )
    return RenderOutput(
        rgb=out_rgb,
        depth=out_depth,
        silhouette=sil,
        features=out_feat,
        radii_px=radii_px,
        visible=visible,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sgtool.render.native", description="Build the native CPU renderer."
    )
    parser.add_argument("--build", action="store_true", help="compile into the cache if missing")
    parser.add_argument("--force", action="store_true", help="recompile even if cached")
    args = parser.parse_args(argv)
    if not (args.build or args.force):
        path = library_path()
        print(f"{path} ({'built' if path.exists() else 'not built; run with --build'})")
        return 0 if path.exists() else 1
    try:
        path = build(force=args.force)
        lib = _bind(path)
    except (OSError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    threads = "OpenMP" if lib.sg_has_openmp() else "std::thread"
    isa = _SIMD_NAMES[lib.sg_simd()]
    print(f"native renderer: {path} ({threads}, {isa}; flags {' '.join(flags())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
