"""Atomic, umask-honouring file and folder writes: the one place outputs touch the disk.

``tempfile.mkstemp`` / ``mkdtemp`` create 0600 files and 0700 folders whatever the umask;
every output here is given the mode a plain ``open`` / ``mkdir`` would (0666 / 0777 minus
the umask) before it is renamed into place. OS failures (read-only location, disk full, a file
in the way) become :class:`~sgtool.errors.OutputError` naming the path; the target is never
left half-written.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from sgtool.errors import OutputError, os_error_message


def current_umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a new output file: 0666 minus the umask (0644 under umask 022)."""
    return 0o666 & ~current_umask()


def dir_mode() -> int:
    """Mode of a new output folder: 0777 minus the umask (0755 under umask 022)."""
    return 0o777 & ~current_umask()


def make_dirs(path: Path) -> Path:
    """``mkdir -p path``; an OSError (a file in the way, read-only) becomes OutputError."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:  # a file where the folder should be
        raise OutputError(
            f"{path}: is a file, not a folder; remove it or choose another path"
        ) from exc
    except OSError as exc:
        raise OutputError(os_error_message(exc, path)) from exc
    return path


def temp_dir(parent: Path, prefix: str, suffix: str = "") -> Path:
    """A fresh temporary folder inside ``parent`` with the umask's folder mode."""
    make_dirs(parent)
    try:
        tmp = Path(tempfile.mkdtemp(dir=parent, prefix=prefix, suffix=suffix))
        os.chmod(tmp, dir_mode())
    except OSError as exc:
        raise OutputError(os_error_message(exc, parent)) from exc
    return tmp


def temp_file(parent: Path, prefix: str, suffix: str = "") -> Path:
    """A fresh, empty temporary file inside ``parent`` with the umask's file mode."""
    make_dirs(parent)
    try:
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=prefix, suffix=suffix)
        try:
            os.fchmod(fd, file_mode())
        finally:
            os.close(fd)
    except OSError as exc:
        raise OutputError(os_error_message(exc, parent)) from exc
    return Path(tmp)


def replace_into(tmp: Path, path: Path) -> None:
    """Rename the finished ``tmp`` onto ``path``; on failure remove ``tmp`` (OutputError)."""
    try:
        if Path(path).is_dir() and not Path(tmp).is_dir():
            raise IsADirectoryError(21, "Is a directory", str(path))
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(os_error_message(exc, path)) from exc


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temp file in the same folder and a rename.

    An existing ``path`` is untouched until the new bytes are safely on disk."""
    path = Path(path)
    tmp = temp_file(path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(os_error_message(exc, path)) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    replace_into(tmp, path)


def replace_dir_atomic(tmp_dir: Path, target: Path) -> None:
    """Move the finished folder ``tmp_dir`` to ``target``, replacing an old one.

    The old ``target`` is moved aside first and put back if the final rename fails."""
    import shutil

    target = Path(target)
    old = None
    if target.exists():
        old = temp_dir(target.parent, prefix=f".{target.name}.old.")
        os.replace(target, old / "x")
    try:
        os.replace(tmp_dir, target)
    except OSError as exc:
        if old is not None:
            os.replace(old / "x", target)
            shutil.rmtree(old, ignore_errors=True)
        raise OutputError(os_error_message(exc, target)) from exc
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
