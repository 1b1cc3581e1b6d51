"""Writing files: atomic writes that keep the umask, checked output paths, strict JSON.

Every file the package writes (models, results, reports, figures) goes through
:func:`atomic_write_bytes`: a temporary file in the target's folder, flushed and
renamed over the target, so a reader never sees half a file and a failure
leaves the old file in place. Targets are checked first (:func:`check_output_file`,
:func:`prepare_output_dir`) so that a long computation is not lost to a path
that cannot be written.
"""

from __future__ import annotations

import json
import math
import os
import stat
import tempfile
import threading
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_write_text", "atomic_write_bytes", "check_output_file", "prepare_output_dir", "dumps_strict",
           "one_blas_thread"]

_BLAS = {"controller": None}
_BLAS_LOCK = threading.Lock()


def one_blas_thread():
    """A context in which numpy's and scipy's BLAS run on one thread.

    A product computed by a threaded BLAS may round differently with another
    number of threads; code whose result must be bit for bit the same on any
    machine setting (the Monte Carlo estimators) runs its products in here.
    The controller is made once (about 0.1 ms per use after that).
    """
    with _BLAS_LOCK:
        if _BLAS["controller"] is None:
            from threadpoolctl import ThreadpoolController

            _BLAS["controller"] = ThreadpoolController()
    return _BLAS["controller"].limit(limits=1, user_api="blas")

_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    with _UMASK_LOCK:  # os.umask can only be read by setting it
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def check_output_file(path) -> Path:
    """Check that ``path`` can take a new regular file; raise :class:`InputError` if not.

    Refused: a symlink, a directory, a device, a FIFO or any other non-regular
    file at ``path``, a missing or non-directory parent, or a parent that is
    not writable. Nothing is written.
    """
    path = Path(path)
    if path.is_symlink():
        raise InputError(f"{path}: is a symbolic link; name a regular file to write")
    if path.exists():
        mode = path.stat().st_mode
        if stat.S_ISDIR(mode):
            raise InputError(f"{path}: is a directory; name a file to write")
        if not stat.S_ISREG(mode):
            raise InputError(f"{path}: is not a regular file (a device, FIFO or socket); refusing to replace it")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"cannot write {path}: no such directory {parent}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"cannot write {path}: the directory {parent} is not writable")
    try:  # the real test (read-only file systems, ACLs): create and remove a file there
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    return path


def prepare_output_dir(path) -> Path:
    """Create the output folder ``path`` if needed and check it is a writable directory."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: exists and is not a directory; name an output folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder {path}: {exc.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise InputError(f"the output folder {path} is not writable")
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename, so no half file is left.

    The file gets the mode of the file it replaces, or ``0o666`` less the
    umask for a new file. The target is checked with :func:`check_output_file`.
    """
    path = check_output_file(path)
    parent = path.parent if str(path.parent) else Path(".")
    mode = path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _finite(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def dumps_strict(obj, **kwargs) -> str:
    """``json.dumps`` of strict JSON: NaN and infinities become ``null`` (never the invalid ``NaN``)."""
    return json.dumps(_finite(obj), allow_nan=False, **kwargs)


def write_folder_atomically(path, files: dict) -> Path:
    """Write the folder ``path`` holding ``files`` (name -> text) whole or not at all.

    The files are written into a temporary sibling folder that is then renamed to ``path``; ``path`` must not
    exist, or be an empty folder (:class:`InputError` otherwise, and nothing is written).
    """
    import shutil

    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_symlink() or (path.exists() and (not path.is_dir() or any(path.iterdir()))):
        raise InputError(f"{path}: exists and is not an empty folder; name a new output folder")
    if not parent.is_dir():
        raise InputError(f"cannot write {path}: no such directory {parent}")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        for name, text in files.items():
            with open(tmp / name, "w", encoding="utf-8", newline="") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
        if path.exists():
            path.rmdir()
        os.rename(tmp, path)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise
    return path
