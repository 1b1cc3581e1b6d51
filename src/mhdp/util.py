"""Writing files: atomic writes that keep the umask, checked output paths, strict JSON.

Every file the package writes (models, results, reports, figures) goes through
:func:`atomic_write_bytes`: a temporary file in the target's folder, flushed and
renamed over the target, so a reader never sees half a file and a failure
leaves the old file in place. Targets are checked first (:func:`check_output_file`,
:func:`prepare_output_dir`) so that a long computation is not lost to a path
that cannot be written.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import stat
import tempfile
import threading
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_write_text", "atomic_write_bytes", "check_output_file", "prepare_output_dir", "dumps_strict",
           "one_blas_thread", "write_files_atomically", "write_folder_atomically", "collect_writes", "register_temporary",
           "forget_temporary", "remove_temporaries", "signals_held", "temporary_folder"]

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
        fd, probe = _new_temp(path, ".probe")
        os.close(fd)
        os.unlink(probe)
        forget_temporary(probe)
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


# ---------------------------------------------------------------------------
# Temporaries: registered, and removed on any signal the process can catch
# ---------------------------------------------------------------------------

_TEMPS: dict = {}  # path -> True for a folder
_TEMPS_LOCK = threading.RLock()
_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGINT", "SIGHUP") if hasattr(signal, n))
_PREVIOUS: dict = {}  # signal -> the handler ours replaced
_DEFER = {"depth": 0, "pending": []}


def remove_temporaries() -> None:
    """Remove every registered temporary file and folder now (what the signal handler does)."""
    import shutil

    with _TEMPS_LOCK:
        items = list(_TEMPS.items())
        _TEMPS.clear()
    for path, is_dir in items:
        try:
            if is_dir:
                shutil.rmtree(path, ignore_errors=True)
            else:
                os.unlink(path)
        except OSError:
            pass


def _on_signal(signum, frame):
    """SIGTERM / SIGINT / SIGHUP while temporaries exist: remove them, then do what the signal did before.

    Inside a section that must not be cut (the renames of a set of files) the signal is held until its end.
    A Python handler that was there before is called (Ctrl-C still raises KeyboardInterrupt); if it stops
    the process (raises), the temporaries are removed first. The default action is kept: the temporaries are
    removed and the process dies of the same signal (exit status 128 + the signal's number).
    """
    if _DEFER["depth"]:
        _DEFER["pending"].append(signum)
        return
    prev = _PREVIOUS.get(signum)
    if callable(prev):
        try:
            prev(signum, frame)
        except BaseException:
            remove_temporaries()
            raise
        return
    remove_temporaries()
    signal.signal(signum, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signum})
    os.kill(os.getpid(), signum)
    os._exit(128 + int(signum))  # pragma: no cover - the signal ends the process first


def _install_handlers() -> None:
    if threading.current_thread() is not threading.main_thread():
        return  # only the main thread may set handlers; one installed there covers every thread
    for sig in _SIGNALS:
        current = signal.getsignal(sig)
        if current is _on_signal or current == signal.SIG_IGN:
            continue  # ours already, or ignored on purpose (nohup, workers): keep it
        _PREVIOUS[sig] = current
        try:
            signal.signal(sig, _on_signal)
        except (ValueError, OSError):  # pragma: no cover - not allowed here
            _PREVIOUS.pop(sig, None)


def _restore_handlers() -> None:
    if threading.current_thread() is not threading.main_thread():
        return
    for sig, prev in list(_PREVIOUS.items()):
        if signal.getsignal(sig) is _on_signal:
            signal.signal(sig, signal.SIG_DFL if prev is None else prev)
        del _PREVIOUS[sig]


def register_temporary(path, is_dir: bool = False) -> None:
    """Record a temporary (file or folder) to remove if a signal stops the process before it is renamed or removed."""
    with _TEMPS_LOCK:
        _TEMPS[str(path)] = bool(is_dir)
        _install_handlers()


def forget_temporary(path) -> None:
    """The temporary ``path`` is renamed or removed: nothing to clean any more."""
    with _TEMPS_LOCK:
        _TEMPS.pop(str(path), None)
        if not _TEMPS and not _DEFER["depth"]:
            _restore_handlers()


@contextlib.contextmanager
def signals_held():
    """A section that a catchable signal does not cut: SIGTERM / SIGINT / SIGHUP are acted on at its end."""
    with _TEMPS_LOCK:
        _install_handlers()
        _DEFER["depth"] += 1
    try:
        yield
    finally:
        with _TEMPS_LOCK:
            _DEFER["depth"] -= 1
            pending = [] if _DEFER["depth"] else list(_DEFER["pending"])
            if not _DEFER["depth"]:
                _DEFER["pending"].clear()
        for sig in pending[:1]:
            _on_signal(sig, None)
        if not pending:
            with _TEMPS_LOCK:
                if not _TEMPS and not _DEFER["depth"]:
                    _restore_handlers()


@contextlib.contextmanager
def temporary_folder(prefix: str, dir=None):
    """``tempfile.TemporaryDirectory`` whose folder is also removed if a signal stops the process."""
    import shutil

    with signals_held():
        path = tempfile.mkdtemp(prefix=prefix, dir=dir)
        register_temporary(path, is_dir=True)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
        forget_temporary(path)


def _new_temp(path: Path, suffix: str = ".tmp"):
    """A registered temporary file beside ``path``: (fd, name)."""
    parent = path.parent if str(path.parent) else Path(".")
    with signals_held():
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=parent)
        register_temporary(tmp)
    return fd, tmp


def _write_fd(fd: int, data) -> None:
    """Write all of ``data`` to ``fd`` (short writes continued) and flush it to the disk."""
    view = memoryview(data).cast("B")
    while view:
        n = os.write(fd, view[:1 << 20])
        view = view[n:]
    os.fsync(fd)


def _unique_sibling(path: Path, suffix: str) -> Path:
    import secrets

    return path.with_name(f".{path.name}.{secrets.token_hex(6)}{suffix}")


_COLLECT = threading.local()


@contextlib.contextmanager
def collect_writes():
    """Collect, instead of writing, what :func:`atomic_write_bytes` is asked to write in this thread.

    Yields a dict (path -> bytes) to hand to :func:`write_files_atomically`, so that files made by
    functions that write one file (``MHDP.save``) are written together as a set. Each path is
    checked (:func:`check_output_file`) when it is collected.
    """
    files: dict = {}
    stack = getattr(_COLLECT, "stack", None)
    if stack is None:
        stack = _COLLECT.stack = []
    stack.append(files)
    try:
        yield files
    finally:
        stack.pop()


def write_files_atomically(files: dict) -> list:
    """Write the set ``files`` (path -> bytes): every new file, or none of them.

    Every target is checked first (:func:`check_output_file`); then every file is written to a temporary
    beside its target and flushed to the disk; only then are the temporaries renamed over their targets.
    On any failure (a full disk, an error, a signal) before the renames, the temporaries are removed and
    every old file is untouched. A failed rename puts back the files already renamed (the old files are
    kept as hard links, or renamed aside where links are not supported, until the set is in place).
    SIGTERM, SIGINT and SIGHUP are held during the renames (acted on right after), and remove the
    temporaries at any other moment. Only a process killed outright (SIGKILL, power loss) between two
    renames can leave a mixed set: the first files new, the others old, with the hidden temporaries
    ``.NAME.*.tmp`` of the new ones and ``.NAME.*.old`` of the old ones beside them.
    New files get ``0o666`` less the umask; a replaced file keeps its mode.
    Returns the paths, in order.
    """
    targets = [Path(p) for p in files]
    seen: dict = {}
    for t in targets:
        key = os.path.realpath(t)
        if key in seen:
            raise InputError(f"cannot write {t}: named twice in one set of files (also as {seen[key]})")
        seen[key] = t
    stack = getattr(_COLLECT, "stack", None)
    if stack:
        for t, data in zip(targets, files.values()):
            stack[-1][check_output_file(t)] = bytes(data)
        return targets
    for t in targets:
        check_output_file(t)
    temps: dict = {}
    current = None
    try:
        for t, data in zip(targets, files.values()):
            current = t
            mode = t.stat().st_mode & 0o7777 if t.exists() else 0o666 & ~_umask()
            fd, tmp = _new_temp(t)
            temps[t] = tmp
            try:
                _write_fd(fd, data)
            finally:
                os.close(fd)
            os.chmod(tmp, mode)
        current = None
        with signals_held():
            _rename_set(targets, temps)
        _sync_dirs(targets)
    except BaseException as exc:
        for tmp in temps.values():
            try:
                os.unlink(tmp)
            except OSError:
                pass
            forget_temporary(tmp)
        if isinstance(exc, OSError):
            where = current if current is not None else getattr(exc, "target", targets[0])
            raise InputError(f"cannot write {where}: {exc.strerror or exc}"
                             + (f" (none of the {len(targets)} files was written; the old ones are untouched)"
                                if len(targets) > 1 else "")) from None
        raise
    return targets


def _rename_set(targets: list, temps: dict) -> None:
    """Rename every temporary over its target; on a failure put every target back as it was."""
    one = len(targets) == 1  # one rename is atomic by itself: nothing to put back
    backups: dict = {}  # target -> (backup path, linked?)
    renamed = []
    try:
        for t in targets:
            if not one and t.exists():
                b = _unique_sibling(t, ".old")
                try:
                    os.link(t, b)
                    backups[t] = (b, True)
                except OSError:  # no hard links here: rename it aside (the target is missing for a moment)
                    os.rename(t, b)
                    backups[t] = (b, False)
            try:
                os.replace(temps[t], t)
            except OSError as exc:
                exc.target = t
                raise
            forget_temporary(temps[t])
            renamed.append(t)
    except BaseException:
        for t in reversed(targets):
            b = backups.get(t)
            try:
                if b is not None and (t in renamed or not b[1]):
                    os.replace(b[0], t)
                    backups.pop(t)
                elif b is None and t in renamed:
                    os.unlink(t)
            except OSError:
                pass
        raise
    finally:
        for b, _ in backups.values():
            try:
                os.unlink(b)
            except OSError:
                pass


def _sync_dirs(targets: list) -> None:
    for d in {os.path.dirname(os.path.abspath(t)) for t in targets}:
        try:
            fd = os.open(d, os.O_RDONLY)
        except OSError:
            continue
        try:
            os.fsync(fd)
        except OSError:
            pass
        finally:
            os.close(fd)


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename, so no half file is left.

    The file gets the mode of the file it replaces, or ``0o666`` less the
    umask for a new file. The target is checked with :func:`check_output_file`.
    The temporary is removed on a failure and on SIGTERM / SIGINT / SIGHUP
    (see :func:`write_files_atomically`, of which this is the one-file case).
    Inside :func:`collect_writes` the bytes are collected instead.
    """
    return write_files_atomically({Path(path): data})[0]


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


def check_output_folder(path) -> Path:
    """A folder to create, checked before any work: it must not exist or be empty, and its parent must be a
    writable folder (InputError otherwise)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_symlink() or (path.exists() and (not path.is_dir() or any(path.iterdir()))):
        raise InputError(f"{path}: exists and is not an empty folder; name a new output folder")
    if not parent.is_dir():
        raise InputError(f"cannot write {path}: no such directory {parent}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"cannot write {path}: the folder {parent} is not writable")
    return path


def write_folder_atomically(path, files: dict) -> Path:
    """Write the folder ``path`` holding ``files`` (name -> text) whole or not at all.

    The files are written into a temporary sibling folder that is then renamed to ``path``; ``path`` must not
    exist, or be an empty folder (:class:`InputError` otherwise, and nothing is written).
    """
    import shutil

    path = check_output_folder(path)
    parent = path.parent if str(path.parent) else Path(".")
    try:
        with signals_held():
            tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent))
            register_temporary(tmp, is_dir=True)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror}") from None
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        for name, text in files.items():
            with open(tmp / name, "w", encoding="utf-8", newline="") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
        with signals_held():
            if path.exists():
                path.rmdir()
            os.rename(tmp, path)
            forget_temporary(tmp)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        forget_temporary(tmp)
        if isinstance(exc, OSError):
            raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise
    return path
