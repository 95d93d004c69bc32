"""Building the native CPU renderer: compiler, flags, the per-user cache and its pruning.

The kernels (``render/native/rasterize.cpp``, the renderer, and ``render/native/losses.cpp``,
the fused losses and Adam step of :mod:`sgtool.slam.fused`) are plain C++ with a C ABI, compiled
together into one library with the same flags, so building it needs
only a C++ compiler (no Python or torch headers, and this module imports no torch). It is
compiled once, on first use or by ``python -m sgtool.render.native --build``, into a per-user
cache (``$SGTOOL_CACHE``, else ``$XDG_CACHE_HOME/sgtool``, else ``~/.cache/sgtool``) under a
folder named by a hash of the sources and the flags. Loading and calling the library is
:mod:`sgtool.render.native`.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["build", "cache_dir", "compiler", "flags", "library_path", "prune_stale_builds"]

log = logging.getLogger(__name__)

SOURCE = Path(__file__).resolve().parent / "native" / "rasterize.cpp"
#: every source compiled into the library (one compiler call, same flags)
SOURCES = (SOURCE, SOURCE.parent / "losses.cpp")
#: headers the sources include (part of the build's hash, not passed to the compiler)
HEADERS = (SOURCE.parent / "exp_neg.h",)
#: compiler flags; no FMA contraction, so the AVX2 and scalar paths give bitwise equal results
BASE_FLAGS = (
    "-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", "-fno-math-errno", "-ffp-contract=off"
)  # fmt: skip
#: OpenMP when the compiler has it (threads shared with torch's libgomp pool), else std::thread
OPENMP_FLAGS = ("-fopenmp",)
LIB_NAME = "libsgtool_rasterize.so"


def cpu_flags() -> tuple[str, ...]:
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


def compiler() -> str | None:
    """The C++ compiler to use: ``$CXX``, else the first of c++, g++, clang++ on the PATH."""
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


def flags() -> tuple[str, ...]:
    """Compiler flags of a build (without OpenMP, which :func:`build` tries first)."""
    return BASE_FLAGS + cpu_flags()


def library_path() -> Path:
    """Where the compiled kernel for these sources and flags lives (may not exist yet)."""
    h = hashlib.sha256()
    for src in (*SOURCES, *HEADERS):
        h.update(src.read_bytes())
    h.update(" ".join(flags()).encode())
    h.update(platform.machine().encode())
    return cache_dir() / f"native-{h.hexdigest()[:16]}" / LIB_NAME


#: cached builds of other sources or flags unused for this long are removed by build()
STALE_DAYS = 30


def prune_stale_builds(keep: Path, max_age_days: float = STALE_DAYS) -> list[Path]:
    """Remove ``native-*`` cache folders (other than ``keep``'s) whose library was last
    modified or loaded more than ``max_age_days`` ago; return the removed folders.

    Other checkouts of sgtool share the cache, so only old folders go; a removed one is simply
    rebuilt (seconds) if something still needs it.
    """
    import time

    root = keep.parent.parent
    cutoff = time.time() - max_age_days * 86400
    removed = []
    for folder in root.glob("native-*"):
        if folder == keep.parent or not folder.is_dir():
            continue
        lib = folder / LIB_NAME
        try:
            stamp = lib.stat() if lib.exists() else folder.stat()
            last_used = max(stamp.st_mtime, stamp.st_atime)
        except OSError:
            continue
        if last_used < cutoff:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def build(force: bool = False) -> Path:
    """Compile the kernel into the cache (atomically) unless it is there; return its path.

    Tries with OpenMP first, then without it (std::thread). Raises RuntimeError with the
    compiler's message when no build is possible.
    """
    target = library_path()
    if target.exists() and not force:
        return target
    cxx = compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (install g++ or set CXX)")
    target.parent.mkdir(parents=True, exist_ok=True)
    errors = []
    for extra in (OPENMP_FLAGS, ()):
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
        os.close(fd)
        cmd = [cxx, *flags(), *extra, *(str(src) for src in SOURCES), "-o", tmp]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            ok, message = proc.returncode == 0, proc.stderr.strip()[-2000:]
        except (OSError, subprocess.TimeoutExpired) as exc:
            ok, message = False, str(exc)
        if ok:
            if not extra:
                log.info("native renderer built without OpenMP (std::thread): %s", cxx)
            os.replace(tmp, target)  # atomic: concurrent builders never see half a library
            for folder in prune_stale_builds(target):
                log.info("removed a stale native build: %s", folder)
            return target
        errors.append(f"{' '.join(cmd)}:\n{message}")
        Path(tmp).unlink(missing_ok=True)
    first = next((ln for ln in message.splitlines() if ln.strip()), "no message")
    raise RuntimeError(f"compiling {SOURCE.name} with {cxx} failed: {first}\n" + "\n".join(errors))
