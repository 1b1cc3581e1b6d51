"""Hostile operations (issue 24): sets of files written as sets, temporaries removed on signals, parallel and
cluster failures as one line. Every case is a row of a table; nothing needs ../shared, and Ray is faked (a module
put in ``sys.modules``): what truly needs Ray is in tests/test_parallel.py and skips without it.
"""

import errno
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import numpy as np
import pytest

from conftest import write_generic
from mhdp import _parallel, util
from mhdp.cli import main
from mhdp.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


def _listing(folder):
    return sorted(p.name for p in Path(folder).iterdir())


def _old_set(folder, names):
    for i, n in enumerate(names):
        (folder / n).write_bytes(f"old {i}\n".encode())
    return {n: (folder / n).read_bytes() for n in names}


# --------------------------------------------------------------------------- a full disk, a failed rename


def _disk_fills_after(monkeypatch, limit):
    """os.write that fails with ENOSPC once ``limit`` bytes are written (a short write reaches the limit first)."""
    real = os.write
    state = {"written": 0}

    def write(fd, data):
        room = limit - state["written"]
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = real(fd, bytes(data[:room]))
        state["written"] += n
        return n

    monkeypatch.setattr(os, "write", write)


SIZES = [1000, 3000, 500]


@pytest.mark.parametrize("old", [True, False], ids=["old-set", "no-old-set"])
@pytest.mark.parametrize("limit", [0, 1, 999, 1000, 2500, 4499], ids=lambda n: f"full-after-{n}B")
def test_a_full_disk_writes_none_of_the_set(tmp_path, monkeypatch, limit, old):
    names = ["M.npz", "M-1.npz", "M-2.npz"]
    before = _old_set(tmp_path, names) if old else {}
    files = {tmp_path / n: bytes([i + 1]) * size for i, (n, size) in enumerate(zip(names, SIZES))}
    _disk_fills_after(monkeypatch, limit)
    with pytest.raises(InputError, match="No space left on device.*none of the 3 files was written") as info:
        util.write_files_atomically(files)
    assert "\n" not in str(info.value)
    assert _listing(tmp_path) == sorted(before), "a temporary or a new file was left"
    assert {n: (tmp_path / n).read_bytes() for n in before} == before


def test_the_whole_set_is_written_when_the_disk_has_room(tmp_path, monkeypatch):
    names = ["M.npz", "M-1.npz", "M-2.npz"]
    _old_set(tmp_path, names)
    os.chmod(tmp_path / "M-1.npz", 0o600)
    files = {tmp_path / n: bytes([i + 1]) * size for i, (n, size) in enumerate(zip(names, SIZES))}
    _disk_fills_after(monkeypatch, sum(SIZES))  # exactly enough
    assert util.write_files_atomically(files) == list(files)
    assert _listing(tmp_path) == sorted(names)
    assert all(p.read_bytes() == data for p, data in files.items())
    assert (tmp_path / "M-1.npz").stat().st_mode & 0o777 == 0o600  # a replaced file keeps its mode


@pytest.mark.parametrize("links", [True, False], ids=["hard-links", "no-hard-links"])
@pytest.mark.parametrize("fails_at", [1, 2, 3], ids=lambda k: f"rename-{k}-fails")
def test_a_failed_rename_puts_the_old_set_back(tmp_path, monkeypatch, fails_at, links):
    names = ["A.npz", "B.npz", "C.npz"]
    before = _old_set(tmp_path, names[:2])  # C is new
    real_replace = os.replace
    calls = {"n": 0}

    def replace(src, dst, *a, **kw):
        if str(src).endswith(".tmp"):
            calls["n"] += 1
            if calls["n"] == fails_at:
                raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real_replace(src, dst, *a, **kw)

    monkeypatch.setattr(os, "replace", replace)
    if not links:
        def no_link(*a, **kw):
            raise OSError(errno.EPERM, os.strerror(errno.EPERM))

        monkeypatch.setattr(os, "link", no_link)
    with pytest.raises(InputError, match=f"cannot write .*{names[fails_at - 1]}: Input/output error"):
        util.write_files_atomically({tmp_path / n: b"new " + n.encode() for n in names})
    assert _listing(tmp_path) == sorted(before)
    assert {n: (tmp_path / n).read_bytes() for n in before} == before


@pytest.mark.parametrize("files, message", [
    (lambda d: {d / "a.npz": b"1", d / "sub" / ".." / "a.npz": b"2"}, "named twice"),
    (lambda d: {d / "a.npz": b"1", d / "sub": b"2"}, "is a directory"),
    (lambda d: {d / "a.npz": b"1", d / "nowhere" / "b.npz": b"2"}, "no such directory"),
], ids=["same-file-twice", "a-directory", "missing-folder"])
def test_a_bad_target_is_refused_before_anything_is_written(tmp_path, files, message):
    (tmp_path / "sub").mkdir()
    with pytest.raises(InputError, match=message):
        util.write_files_atomically(files(tmp_path))
    assert _listing(tmp_path) == ["sub"]


# --------------------------------------------------------------------------- fit --ensemble on a full disk


@pytest.fixture(scope="module")
def fit_dir(tmp_path_factory, small_data):
    return write_generic(tmp_path_factory.mktemp("opsdata"), small_data, small_data.modalities[:3], labels=False)


@pytest.mark.parametrize("where", ["first", "second", "last"])
def test_fit_ensemble_on_a_disk_that_fills_keeps_the_old_ensemble(tmp_path, fit_dir, monkeypatch, capsys, where):
    names = ["M.npz", "M-1.npz", "M-2.npz"]
    before = _old_set(tmp_path, names)
    real = util.write_files_atomically
    seen = {}

    def measured(files):  # the disk fills inside the model named by ``where``
        sizes = [len(b) for b in files.values()]
        seen["sizes"] = sizes
        limit = {"first": sizes[0] // 2, "second": sizes[0] + 10, "last": sum(sizes) - 1}[where]
        _disk_fills_after(monkeypatch, limit)
        return real(files)

    monkeypatch.setattr(util, "write_files_atomically", measured)
    rc = main(["fit", str(fit_dir), "-o", str(tmp_path / "M.npz"), "--ensemble", "3", "--iterations", "3", "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "No space left on device" in err and "Traceback" not in err, err
    assert len(seen["sizes"]) == 3
    assert _listing(tmp_path) == sorted(names)
    assert {n: (tmp_path / n).read_bytes() for n in names} == before


def test_fit_ensemble_writes_the_set(tmp_path, fit_dir):
    names = ["M.npz", "M-1.npz"]
    _old_set(tmp_path, names)
    assert main(["fit", str(fit_dir), "-o", str(tmp_path / "M.npz"), "--ensemble", "2", "--iterations", "3", "-q"]) == 0
    from mhdp.model import MHDP

    assert _listing(tmp_path) == sorted(names)
    seeds = {MHDP.load(tmp_path / n).random_state for n in names}
    assert len(seeds) == 2


# --------------------------------------------------------------------------- signals during a save

_SIGNAL_SCRIPT = textwrap.dedent("""
    import os, signal, sys, time
    from pathlib import Path
    from mhdp import util
    folder, stage, mode = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
    if mode == "ignored":
        signal.signal(getattr(signal, sys.argv[4]), signal.SIG_IGN)
    elif mode == "own-handler":
        def own(signum, frame):
            raise SystemExit(3)
        signal.signal(getattr(signal, sys.argv[4]), own)
    real_fsync, real_replace = os.fsync, os.replace
    count = {"fsync": 0, "replace": 0}
    def slow_fsync(fd):
        count["fsync"] += 1
        if stage == "writing" and count["fsync"] == 2:  # the first temporary is written, the second being written
            print("ready", flush=True)
            time.sleep(1 if mode == "ignored" else 10)
        return real_fsync(fd)
    def slow_replace(src, dst):
        count["replace"] += 1
        if stage == "renaming" and count["replace"] == 2:  # one file of the set renamed, two to go
            print("ready", flush=True)
            time.sleep(0.7)
        return real_replace(src, dst)
    os.fsync, os.replace = slow_fsync, slow_replace
    util.write_files_atomically({folder / n: b"new" * 1000 for n in ("M.npz", "M-1.npz", "M-2.npz")})
    print("done", flush=True)
""")

_SIG = {"SIGTERM": signal.SIGTERM, "SIGINT": signal.SIGINT, "SIGHUP": signal.SIGHUP}


def _run_and_signal(tmp_path, stage, mode, name):
    folder = tmp_path / "out"
    folder.mkdir()
    before = _old_set(folder, ["M.npz", "M-1.npz", "M-2.npz"])
    script = tmp_path / "save.py"
    script.write_text(_SIGNAL_SCRIPT)
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, str(script), str(folder), stage, mode, name], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        proc.send_signal(_SIG[name])
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, out, err, folder, before


@pytest.mark.parametrize("name", ["SIGTERM", "SIGINT", "SIGHUP"])
@pytest.mark.parametrize("stage, mode, code, complete", [
    ("writing", "default", "signal", False),     # dies of the signal; the temporaries go, the old set stays
    ("renaming", "default", "signal", True),     # held until the set is in place, then dies of it
    ("writing", "own-handler", 3, False),        # the program's own handler still runs (it exits 3)
    ("writing", "ignored", 0, True),             # an ignored signal stays ignored (nohup): the save completes
], ids=["during-writes", "during-renames", "own-handler", "ignored"])
def test_a_signal_during_a_save_leaves_no_temporary(tmp_path, name, stage, mode, code, complete):
    rc, out, err, folder, before = _run_and_signal(tmp_path, stage, mode, name)
    expected = -_SIG[name] if code == "signal" else code
    if name == "SIGINT" and code == "signal":
        assert "KeyboardInterrupt" in err  # Ctrl-C still raises KeyboardInterrupt (Python then dies of SIGINT)
    assert rc == expected, err
    assert ("done" in out) == (code == 0)
    assert _listing(folder) == ["M-1.npz", "M-2.npz", "M.npz"], "a temporary was left"
    now = {n: (folder / n).read_bytes() for n in before}
    assert now == ({n: b"new" * 1000 for n in before} if complete else before)


# --------------------------------------------------------------------------- parallel and cluster failures


class _RayError(Exception):
    pass


class _RayTaskError(_RayError):
    pass


class _WorkerCrashedError(_RayError):
    pass


class _Ref:
    def __init__(self, fn, args):
        self.fn, self.args = fn, args


class FakeRay(types.ModuleType):
    """What _parallel uses of Ray, run in this process: tasks are computed when their result is asked for."""

    def __init__(self, init_error=None, get_error=None):
        super().__init__("ray")
        self.exceptions = types.SimpleNamespace(RayError=_RayError, RayTaskError=_RayTaskError,
                                                WorkerCrashedError=_WorkerCrashedError)
        self.init_error, self.get_error = init_error, get_error
        self.initialized, self.init_kw, self.shutdowns = False, None, 0

    def is_initialized(self):
        return self.initialized

    def init(self, **kw):
        self.init_kw = kw
        if self.init_error is not None:
            raise self.init_error
        self.initialized = True

    def shutdown(self):
        self.initialized = False
        self.shutdowns += 1

    def cluster_resources(self):
        return {"CPU": 2.0}

    def put(self, x):
        return x

    def remote(self, **kw):
        def wrap(fn):
            return types.SimpleNamespace(remote=lambda *a: _Ref(fn, a))
        return wrap

    def wait(self, refs, num_returns=1):
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref):
        if self.get_error is not None:
            raise self.get_error
        return ref.fn(*ref.args)

    def cancel(self, ref, force=False):
        pass


def _closed_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def listener():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    yield f"127.0.0.1:{s.getsockname()[1]}"
    s.close()


@pytest.fixture
def full_listener():
    """A loopback port whose accept queue is full: a new connection is never answered (as a firewalled host)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(0)
    port = s.getsockname()[1]
    fill = []
    for _ in range(4):
        c = socket.socket()
        c.setblocking(False)
        try:
            c.connect(("127.0.0.1", port))
        except BlockingIOError:
            pass
        fill.append(c)
    time.sleep(0.1)
    yield f"127.0.0.1:{port}"
    for c in fill:
        c.close()
    s.close()


@pytest.fixture(scope="module")
def eval_files(tmp_path_factory, small_data):
    data = write_generic(tmp_path_factory.mktemp("opsfit"), small_data, small_data.modalities[:3], labels=False)
    test = write_generic(tmp_path_factory.mktemp("opstest"), small_data.subset([0, 20]), small_data.modalities[:3],
                         labels=False)
    model = tmp_path_factory.mktemp("opsmodel") / "m.npz"
    assert main(["fit", str(data), "-o", str(model), "--iterations", "10", "-q"]) == 0
    return model, test


def _evaluate(eval_files, *extra):
    model, test = eval_files
    return main(["evaluate", str(model), str(test), "--observed", "m1", "--methods", "random", "--samples", "60",
                 "-q", *extra])


RAY_CASES = [
    # (the --ray flag, the fake Ray, the expected line)
    (lambda a, c, f: "--ray", dict(init_error=RuntimeError("Failed to start the GCS server.\n  File x, line 3\nboom")),
     "could not start a local Ray cluster: RuntimeError: Failed to start the GCS server.$"),
    (lambda a, c, f: f"--ray={a}", dict(init_error=ConnectionError("could not reach GCS\nretrying...")),
     "could not connect to the Ray cluster at 127.0.0.1:[0-9]+: ConnectionError: could not reach GCS$"),
    (lambda a, c, f: f"--ray=127.0.0.1:{c}", {}, "the Ray cluster at 127.0.0.1:[0-9]+: cannot connect \\(Connection refused\\)"),
    (lambda a, c, f: f"--ray=ray://127.0.0.1:{c}", {}, "the Ray cluster at ray://127.0.0.1:[0-9]+: cannot connect"),
    (lambda a, c, f: f"--ray={f}", {}, "the Ray cluster at 127.0.0.1:[0-9]+: nothing answered within 0.5 s"),
    (lambda a, c, f: "--ray=http://head:8265", {}, "Ray address 'http://head:8265': expected HOST:PORT"),
    (lambda a, c, f: "--ray=head", {}, "Ray address 'head': expected HOST:PORT"),
    (lambda a, c, f: "--ray=head:99999", {}, "Ray address 'head:99999': expected HOST:PORT"),
    (lambda a, c, f: "--ray", dict(get_error=_WorkerCrashedError("The worker died unexpectedly\nlong story")),
     "the Ray cluster failed during the evaluation: _WorkerCrashedError: The worker died unexpectedly$"),
]


@pytest.mark.parametrize("flag, fake, message", RAY_CASES,
                         ids=["local-start-fails", "connect-fails", "nothing-listens", "client-nothing-listens",
                              "no-answer", "http-scheme", "no-port", "bad-port", "node-dies"])
def test_ray_failures_are_one_line(eval_files, monkeypatch, capsys, listener, full_listener, flag, fake, message):
    import re

    ray = FakeRay(**fake)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setattr(_parallel, "RAY_CONNECT_TIMEOUT", 0.5)
    t0 = time.monotonic()
    rc = _evaluate(eval_files, flag(listener, _closed_port(), full_listener))
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and err.count("\n") == 1, err
    assert re.search(message, err.strip().removeprefix("mhdp: error: ")), err
    assert time.monotonic() - t0 < 30  # fails fast (the probe waits 0.5 s at most)
    assert not ray.initialized  # a cluster started here is shut down


def test_a_task_error_from_ray_keeps_its_traceback(eval_files, monkeypatch):
    # an exception of the task's own code is a bug, not a cluster failure: it is not hidden behind one line
    monkeypatch.setitem(sys.modules, "ray", FakeRay(get_error=_RayTaskError("ZeroDivisionError in run_task")))
    with pytest.raises(_RayTaskError):
        _evaluate(eval_files, "--ray")


def test_the_ray_path_with_a_fake_ray_gives_the_serial_result(small_model, small_data, monkeypatch, listener):
    from mhdp.active import RecognitionSettings
    from mhdp.protocol import evaluate

    kw = dict(settings=RecognitionSettings(n_samples=100), objects=[0, 11, 33], seeds=1, random_state=3)
    serial = evaluate(small_model, small_data, ["m1"], ["greedy", "random"], **kw).to_json()
    ray = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setattr(_parallel, "_STATE", {})
    faked = evaluate(small_model, small_data, ["m1"], ["greedy", "random"], backend="ray", ray_address=listener,
                     workers=2, **kw).to_json()
    assert ray.init_kw["address"] == listener and ray.shutdowns == 1
    assert faked.pop("wall")["backend"] == "ray"
    serial.pop("wall")
    assert faked == serial


def test_the_calibration_on_a_fake_ray_gives_the_serial_result(small_model, small_data, monkeypatch, listener):
    from mhdp.active import RecognitionSettings
    from mhdp.diagnostics import information_calibration

    kw = dict(settings=RecognitionSettings(n_samples=100), objects=[0, 11, 33], random_state=3)
    serial = information_calibration(small_model, small_data, ["m1"], **kw)
    ray = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setattr(_parallel, "_STATE", {})
    faked = information_calibration(small_model, small_data, ["m1"], backend="ray", ray_address=listener, workers=2, **kw)
    assert ray.init_kw["address"] == listener and ray.shutdowns == 1
    assert _parallel._STATE["run"] is _parallel.TASK_KINDS["calibration"]  # the tasks ran through the Ray path
    assert faked == serial and all(v["n"] == 3 for v in serial["actions"].values())


@pytest.mark.parametrize("flag, fake, message", [RAY_CASES[i] for i in (0, 2, 8)],
                         ids=["local-start-fails", "nothing-listens", "node-dies"])
def test_calibration_ray_failures_are_one_line(eval_files, monkeypatch, capsys, listener, full_listener, flag, fake,
                                               message):
    import re

    ray = FakeRay(**fake)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setattr(_parallel, "RAY_CONNECT_TIMEOUT", 0.5)
    model, test = eval_files
    rc = main(["calibration", str(model), str(test), "--observed", "m1", "--samples", "60", "-q",
               flag(listener, _closed_port(), full_listener)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and err.count("\n") == 1, err
    assert re.search(message, err.strip().removeprefix("mhdp: error: ")), err
    assert not ray.initialized


@pytest.mark.parametrize("deaths, restarts", [(1, 0), (4, 3)])
def test_workers_that_keep_dying_are_one_line(tmp_path, deaths, restarts):
    spec = {"key": "k", "model_paths": [str(tmp_path / "missing.npz")], "counts": {}}  # no worker can start
    with pytest.raises(_parallel.WorkerDied) as info:
        _parallel._run_processes(spec, [(0, 0, 0, 0, True)], 1, 1, None, max_restarts=restarts)
    text = str(info.value)
    assert f"died {deaths} times" in text and "1 of 1 tasks unfinished" in text and "\n" not in text
    assert info.value.__cause__ is None and info.value.__suppress_context__  # no chained traceback


@pytest.mark.slow
def test_cli_evaluate_workers_killed_four_times(eval_files, monkeypatch, capsys):
    monkeypatch.setenv(_parallel.CRASH_ALWAYS_HOOK, "1")  # the worker that takes task 1 dies, every time
    rc = _evaluate(eval_files, "--workers", "2")
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "worker processes died 4 times" in err and "gave up after 3 fresh pools" in err
