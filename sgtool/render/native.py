"""Native CPU backend: a multithreaded C++ tile rasterizer with forward and backward.

The projection stays in torch (:func:`sgtool.render.projection.project_gaussians`, so autograd
carries gradients to means, radii and the pose); the C++ kernel in ``render/native/rasterize.cpp``
composites the depth-sorted screen-space Gaussians (rgb, features and depth as one channel
matrix, plus the silhouette) and its backward returns gradients for centres, sigmas,
opacities and channels. The math contract is :mod:`sgtool.render.types`, identical to
:func:`sgtool.render.dense.render_dense`.

The kernel is plain C++ with a C ABI, loaded with :mod:`ctypes`: building needs only a C++
compiler (no Python or torch headers). It is compiled once, on first use or by
``python -m sgtool.render.native --build``, into a per-user cache
(``$SGTOOL_CACHE``, else ``$XDG_CACHE_HOME/sgtool``, else ``~/.cache/sgtool``) under a folder
named by a hash of the source and the flags, so later imports just load it. ``import sgtool``
never compiles. If the build is impossible, :func:`is_available` logs one warning and returns
False and ``backend="auto"`` falls back to the reference. ``SGTOOL_NATIVE=0`` disables it.
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.render.projection import project_gaussians
from sgtool.render.types import RenderOutput

__all__ = ["build", "is_available", "library_path", "render_native"]

log = logging.getLogger(__name__)

SOURCE = Path(__file__).resolve().parent / "native" / "rasterize.cpp"
#: C ABI version the Python side expects (sg_abi_version() in rasterize.cpp)
ABI_VERSION = 4
#: compiler flags; no FMA contraction, so the AVX2 and scalar paths give bitwise equal results
BASE_FLAGS = (
    "-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", "-fno-math-errno", "-ffp-contract=off"
)  # fmt: skip
#: OpenMP when the compiler has it (threads shared with torch's libgomp pool), else std::thread
OPENMP_FLAGS = ("-fopenmp",)
_LIB_NAME = "libsgtool_rasterize.so"

_state: dict[str, object] = {"lib": None, "error": None, "warned": False}


def _cpu_flags() -> tuple[str, ...]:
    """-mavx2 -mfma when this x86-64 CPU has both (the cache key includes the choice)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return ()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ()
    flags = next(
        (ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), []
    )
    return ("-mavx2", "-mfma") if {"avx2", "fma"} <= set(flags) else ()


def _compiler() -> str | None:
    env = os.environ.get("CXX")
    if env:
        return shutil.which(env) or env
    for name in ("c++", "g++", "clang++"):
        path = shutil.which(name)
        if path:
            return path
    return None


def cache_dir() -> Path:
    """Root of sgtool's per-user build cache."""
    if os.environ.get("SGTOOL_CACHE"):
        return Path(os.environ["SGTOOL_CACHE"]).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "sgtool"


def _flags() -> tuple[str, ...]:
    return BASE_FLAGS + _cpu_flags()


def library_path() -> Path:
    """Where the compiled kernel for this source and these flags lives (may not exist yet)."""
    h = hashlib.sha256(SOURCE.read_bytes())
    h.update(" ".join(_flags()).encode())
    h.update(platform.machine().encode())
    return cache_dir() / f"native-{h.hexdigest()[:16]}" / _LIB_NAME


def build(force: bool = False) -> Path:
    """Compile the kernel into the cache (atomically) unless it is there; return its path.

    Tries with OpenMP first, then without it (std::thread). Raises RuntimeError with the
    compiler's message when no build is possible.
    """
    target = library_path()
    if target.exists() and not force:
        return target
    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (install g++ or set CXX)")
    target.parent.mkdir(parents=True, exist_ok=True)
    errors = []
    for extra in (OPENMP_FLAGS, ()):
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
        os.close(fd)
        cmd = [cxx, *_flags(), *extra, str(SOURCE), "-o", tmp]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            ok, message = proc.returncode == 0, proc.stderr.strip()[-2000:]
        except (OSError, subprocess.TimeoutExpired) as exc:
            ok, message = False, str(exc)
        if ok:
            if not extra:
                log.info("native renderer built without OpenMP (std::thread): %s", cxx)
            os.replace(tmp, target)  # atomic: concurrent builders never see half a library
            return target
        errors.append(f"{' '.join(cmd)}:\n{message}")
        Path(tmp).unlink(missing_ok=True)
    first = next((ln for ln in message.splitlines() if ln.strip()), "no message")
    raise RuntimeError(f"compiling {SOURCE.name} with {cxx} failed: {first}\n" + "\n".join(errors))


def _bind(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    if lib.sg_abi_version() != ABI_VERSION:
        raise RuntimeError(f"{path} has ABI {lib.sg_abi_version()}, expected {ABI_VERSION}")
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    for suffix in ("f32", "f64"):
        fwd = getattr(lib, f"sg_forward_{suffix}")
        fwd.argtypes = [i64, i64, i64, i64] + [ptr] * 13 + [i64]
        fwd.restype = ctypes.c_int
        bwd = getattr(lib, f"sg_backward_{suffix}")
        bwd.argtypes = [i64, i64, i64, i64] + [ptr] * 7 + [i64] + [ptr] * 10 + [i64]
        bwd.restype = ctypes.c_int
    return lib


def _library(build_if_missing: bool = True) -> ctypes.CDLL | None:
    if _state["lib"] is not None:
        return _state["lib"]  # type: ignore[return-value]
    if os.environ.get("SGTOOL_NATIVE", "1").strip().lower() in ("0", "off", "false", "no"):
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


class _Composite(torch.autograd.Function):
    """Cull-sort-pack + tile compositing of projected Gaussians -> (image [H, W, 3+F+1], sil)."""

    @staticmethod
    def forward(ctx, uv, sigma, depth, opacity, rgb, features, visible, height, width):  # type: ignore[override]
        lib = _library()
        if lib is None:
            raise RuntimeError(f"native renderer unavailable: {_state['error']}")
        uv, sigma, depth, opacity, rgb, features = (
            t.contiguous() for t in (uv, sigma, depth, opacity, rgb, features)
        )
        visible = visible.to(torch.uint8).contiguous()
        n, f = features.shape
        out = uv.new_empty((height, width, 3 + f + 1))
        sil = uv.new_empty((height, width))
        tfinal = uv.new_empty((height, width))
        last = torch.empty((height, width), dtype=torch.int32)
        order = torch.empty((n,), dtype=torch.int32)
        m = ctypes.c_int64(0)
        fn = lib.sg_forward_f64 if uv.dtype == torch.float64 else lib.sg_forward_f32
        rc = fn(
            n, f, height, width,
            _ptr(uv), _ptr(sigma), _ptr(depth), _ptr(opacity), _ptr(rgb), _ptr(features),
            _ptr(visible), _ptr(out), _ptr(sil), _ptr(tfinal), _ptr(last), _ptr(order),
            ctypes.addressof(m), torch.get_num_threads(),
        )  # fmt: skip
        _check(rc, "forward")
        ctx.save_for_backward(uv, sigma, depth, opacity, rgb, features, order, tfinal, last)
        ctx.size = (height, width, m.value)
        return out, sil

    @staticmethod
    @once_differentiable
    def backward(ctx, g_out, g_sil):  # type: ignore[override]
        uv, sigma, depth, opacity, rgb, features, order, tfinal, last = ctx.saved_tensors
        height, width, m = ctx.size
        n, f = features.shape
        g_out = g_out.to(uv.dtype).contiguous()
        g_sil = g_sil.to(uv.dtype).contiguous()
        grads = [torch.empty_like(t) for t in (uv, sigma, depth, opacity, rgb, features)]
        lib = _library()
        fn = lib.sg_backward_f64 if uv.dtype == torch.float64 else lib.sg_backward_f32
        rc = fn(
            n, f, height, width,
            _ptr(uv), _ptr(sigma), _ptr(depth), _ptr(opacity), _ptr(rgb), _ptr(features),
            _ptr(order), m, _ptr(tfinal), _ptr(last), _ptr(g_out), _ptr(g_sil),
            *(_ptr(g) for g in grads), torch.get_num_threads(),
        )  # fmt: skip
        _check(rc, "backward")
        return (*grads, None, None, None)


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
    H, W = camera.height, camera.width  # noqa: N806
    F = features.shape[1]  # noqa: N806
    proj = project_gaussians(means, radii, camera, w2c, near)
    img, sil = _Composite.apply(
        proj.uv, proj.sigma, proj.depth, opacity, rgb, features, proj.visible, H, W
    )  # img: [H, W, 3 + F + 1] = rgb, features, depth
    if work != dtype:
        img, sil = img.to(dtype), sil.to(dtype)
    return RenderOutput(
        rgb=img[..., :3],
        depth=img[..., 3 + F],
        silhouette=sil,
        features=img[..., 3 : 3 + F],
        radii_px=proj.radii_px,
        visible=proj.visible,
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
    print(f"native renderer: {path} ({threads}; flags {' '.join(_flags())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
