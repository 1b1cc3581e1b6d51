"""Running the per-object tasks of evaluate and of the calibration on worker processes or on a Ray cluster.

:func:`mhdp.protocol.evaluate` splits its work into *tasks*: one test object
for one seed, every method of that object together (they share the object's
recognitions, which is what makes the comparison paired);
:func:`mhdp.diagnostics.information_calibration` into one task per test object
(every action's predicted and realised gain). The spec's ``kind``
(``"evaluate"`` or ``"calibration"``) says which task function of
:mod:`mhdp._tasks` the workers run (:data:`TASK_KINDS`). Each task is a pure
function of plain data -- the object's counts, its reference category, its
seed (derived up front from the run's seed and the task's position, never
from the order of completion) -- and of the run's settings, so the tasks can
run anywhere in any order and the combined result is bit for bit the serial
one.

What crosses to a worker is plain data only: the model (every model of an
ensemble) as the bytes or the path of the ``.npz`` written by :meth:`MHDP.save` (read back with
``allow_pickle=False`` by :meth:`MHDP.load`), the settings as numbers,
strings, lists and dicts, each object's counts as arrays. Every worker
rebuilds the :class:`~mhdp.active.ActivePerception` and the protocol's setup
from these once and keeps it for its later tasks. What comes back is the
runs' arrays and lists. (The transport between processes -- multiprocessing
queues, Ray's object store -- serialises these containers; nothing of the
estimator's internals is pickled.)

Backends
--------
``"processes"``
    A :class:`concurrent.futures.ProcessPoolExecutor` with the ``spawn``
    start method (numba's threading layer is not safe across ``fork``). A
    worker that dies (killed, out of memory) breaks the pool: the tasks that
    had not finished are resubmitted to a fresh pool (at most
    ``max_restarts`` times). Workers ignore SIGINT; on Ctrl-C (or any error)
    the parent cancels the queued tasks and terminates the workers.
``"ray"``
    Remote tasks on the Ray cluster at ``ray_address`` (a local one, with
    ``workers x threads`` CPUs, when no address is given and Ray is not
    initialised yet). Each task asks for ``threads`` CPUs (at most the
    cluster's); a task whose worker
    dies is retried by Ray (``max_retries``); on Ctrl-C the tasks in flight
    are cancelled (``ray.cancel(force=True)``; a local cluster started here is shut down instead). The nodes must have mhdp
    installed (the same version). A ``HOST:PORT`` or ``ray://HOST[:PORT]``
    address is first probed with a TCP connection of at most
    ``RAY_CONNECT_TIMEOUT`` seconds, so that an address where nothing listens
    fails at once instead of leaving Ray to wait.

Failures
--------
Workers that keep dying (:class:`WorkerDied`) and a Ray cluster that cannot be
started or reached, or whose nodes die (:class:`ClusterError`), raise an
:class:`ExecutionError` of one line naming what happened (the CLI prints it
as ``mhdp: error: ...`` and exits 2). Bad input found by a worker is an
:class:`~mhdp.errors.InputError` naming the object, as in a serial run.

Threads
-------
numba's parallel kernels use every core by default, so a serial evaluation
already keeps all cores busy. Each worker therefore runs its kernels on
``threads`` threads (``numba.set_num_threads`` in the worker), by default
``max(1, cores // workers)`` for processes and 1 for Ray, so that
``workers x threads <= cores``. The kernels give the same bits whatever the
thread count.

Test hook
---------
The environment variable ``MHDP_TEST_CRASH_ONCE="<task index>:<marker file>"``
makes the worker that runs that task exit abruptly (``os._exit``) when the
marker file does not exist yet, after creating it: the task dies once, as if
the worker were killed, and must be rerun. It is read in the worker and meant
for the tests only. ``MHDP_TEST_CRASH_ALWAYS="<task index>"`` makes every worker
that starts that task exit so (a worker killed again and again), for the
tests of giving up.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
import time
from pathlib import Path

from ._tasks import Setup, calibration_task, run_task
from .active import ActivePerception, RecognitionSettings
from .decision import AdaptiveMC
from ._validation import check_int
from .errors import InputError
from .model import MHDP
from .selection import StopRule
from .util import temporary_folder

__all__ = ["BACKENDS", "TASK_KINDS", "ClusterError", "ExecutionError", "WorkerDied", "available_cores", "check_execution",
           "cluster", "default_threads", "execute", "local_threads", "run_tasks"]

BACKENDS = ("processes", "ray")
CRASH_HOOK = "MHDP_TEST_CRASH_ONCE"
CRASH_ALWAYS_HOOK = "MHDP_TEST_CRASH_ALWAYS"
RAY_CONNECT_TIMEOUT = 5.0  # seconds: the probe of a --ray address before Ray is asked to connect
#: The task function of each kind of spec: ``fn(setup, counts, task) -> dict`` (see :mod:`mhdp._tasks`).
TASK_KINDS = {"evaluate": run_task, "calibration": calibration_task}

# per worker process: the setup built from the spec, keyed by the spec's digest
_STATE: dict = {}


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def kernel_threads() -> int:
    """numba's kernel threads in this process now."""
    import numba

    return int(numba.get_num_threads())


def default_threads(workers: int, backend: str) -> int:
    """Kernel threads per worker by default: ``cores // workers`` for processes (at least 1), 1 for Ray."""
    if backend == "ray":
        return 1
    return max(1, available_cores() // max(1, workers))


# ---------------------------------------------------------------------------
# Worker side
# ---------------------------------------------------------------------------


def _set_threads(threads) -> None:
    if threads is None:
        return
    import numba

    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


def _build_setup(spec: dict):
    """The run's setup from the plain spec (the models read from their .npz, allow_pickle=False)."""
    if spec.get("model_paths") is not None:
        models = [MHDP.load(p) for p in spec["model_paths"]]
    else:
        models = []
        with temporary_folder("mhdp-worker-") as tmp:
            for c, blob in enumerate(spec["model_bytes"]):
                path = Path(tmp) / f"model{c}.npz"
                path.write_bytes(blob)
                models.append(MHDP.load(path))
    opt = dict(spec["options"])
    if "mc" in opt:  # evaluate's decision options (the calibration has none)
        opt["mc"] = None if opt["mc"] is None else AdaptiveMC(**opt["mc"])
    if "stop" in opt:
        opt["stop"] = StopRule(**opt["stop"])
    ap = ActivePerception(models, {a: tuple(v) for a, v in spec["actions"].items()}, RecognitionSettings(**spec["settings"]))
    return Setup(ap, tuple(spec["initial"]), tuple(spec["methods"]), list(spec["cand"]), opt)


def _setup_for(spec: dict):
    if _STATE.get("key") != spec["key"]:
        _STATE.clear()
        _STATE["setup"] = _build_setup(spec)
        _STATE["counts"] = spec["counts"]
        _STATE["run"] = TASK_KINDS[spec.get("kind", "evaluate")]
        _STATE["key"] = spec["key"]
    return _STATE["setup"]


def _crash_hook(index: int) -> None:
    """The test hook (see the module docstring): die once on the named task."""
    if os.environ.get(CRASH_ALWAYS_HOOK, "").strip() == str(index):
        os._exit(70)
    hook = os.environ.get(CRASH_HOOK)
    if not hook:
        return
    which, _, marker = hook.partition(":")
    if which.strip() == str(index) and marker and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os._exit(70)


def _init_process_worker(spec: dict, threads) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates the workers
    _set_threads(threads)
    _setup_for(spec)


def _process_task(task: tuple) -> dict:
    _crash_hook(task[0])
    return _STATE["run"](_STATE["setup"], _STATE["counts"], task)


def _ray_task(spec: dict, threads, task: tuple) -> dict:
    _set_threads(threads)
    _crash_hook(task[0])
    setup = _setup_for(spec)
    return _STATE["run"](setup, _STATE["counts"], task)


@contextlib.contextmanager
def local_threads(threads):
    """numba's kernel threads set to ``threads`` in this process for the block (None: unchanged)."""
    if threads is None:
        yield
        return
    previous = kernel_threads()
    _set_threads(threads)
    try:
        yield
    finally:
        _set_threads(previous)


# ---------------------------------------------------------------------------
# Parent side
# ---------------------------------------------------------------------------


class ExecutionError(RuntimeError):
    """The work could not be run (not bad input): workers that keep dying, a cluster that fails. One line."""


class WorkerDied(ExecutionError):
    """Worker processes kept dying: the evaluation gave up after ``max_restarts`` fresh pools."""


class ClusterError(ExecutionError):
    """The Ray cluster could not be started or reached, or failed during the run."""


def _first_line(exc) -> str:
    from ._validation import printable

    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[0] if lines else type(exc).__name__
    return printable(text if len(text) <= 300 else text[:297] + "...")


def check_execution(workers, backend, threads):
    """``(workers, backend, threads)`` checked: the execution options of evaluate and of the calibration."""
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if workers is None:
        if backend != "ray":
            raise InputError("workers=None (as many as the cluster allows) needs backend='ray'")
    else:
        workers = check_int("workers", workers, minimum=1)
    if threads is not None:
        threads = check_int("threads", threads, minimum=1)
    return workers, backend, threads


def execute(kind: str, setup: Setup, plain_options: dict, models, counts: dict, tasks: list, *, workers, backend: str,
            threads=None, ray_address=None, on_result=None) -> list:
    """The results of ``tasks`` of ``kind`` (:data:`TASK_KINDS`) in task order: in this process, or on workers.

    ``workers=1`` with the processes backend runs them here on ``setup`` (with
    ``threads`` kernel threads when given); otherwise the setup travels as a
    spec (its options as ``plain_options``) to :func:`run_tasks`. A task's bad
    input raises :class:`_TaskError` (the caller names the object).
    """
    fn = TASK_KINDS[kind]
    if workers == 1 and backend == "processes":
        out = []
        with local_threads(threads):
            for task in tasks:
                res = fn(setup, counts, task)
                if "error" in res:
                    raise _TaskError(res["row"], res["error"])
                out.append(res)
                if on_result is not None:
                    on_result(res)
        return out
    spec = {"kind": kind, "initial": list(setup.initial), "methods": list(setup.methods), "cand": list(setup.cand),
            "actions": {a: list(v) for a, v in setup.ap.actions.items()}, "settings": setup.ap.settings.to_dict(),
            "options": plain_options, "counts": counts}
    return run_tasks(spec, models, tasks, workers=workers, backend=backend, threads=threads, ray_address=ray_address,
                     on_result=on_result)


def run_tasks(spec: dict, models, tasks: list, *, workers: int | None, backend: str, threads=None, ray_address=None,
              on_result=None, max_restarts: int = 3) -> list:
    """Run ``tasks`` on ``workers`` workers; the results in task order.

    Parameters
    ----------
    spec : dict
        The setup as plain data (see :func:`_build_setup`), without the model;
        ``counts`` holds the evaluated objects' rows (modality -> array);
        ``kind`` names the task function (:data:`TASK_KINDS`, default ``"evaluate"``).
    models : sequence of MHDP
        The model, or every model of an ensemble: each written once to a
        temporary ``.npz`` (processes: their paths are sent; Ray: their bytes,
        put once in the object store).
    tasks : list of tuple
        evaluate: ``(index, row, reference, object seed, keep details)``; calibration:
        ``(index, row, label, object seed)``; index = position.
    workers : int or None
        Processes, or Ray tasks in flight (None: as many as the cluster's CPUs allow).
    backend : {"processes", "ray"}
    threads : int or None
        Kernel threads per worker (default :func:`default_threads`).
    on_result : callable, optional
        Called with each result as it arrives (progress).
    max_restarts : int
        Fresh process pools after a worker died, at most (Ray: task retries).
    """
    with temporary_folder("mhdp-eval-") as tmp:
        paths = [Path(tmp) / f"model{c}.npz" for c in range(len(models))]
        digest = hashlib.sha256()
        for m, path in zip(models, paths):
            m.save(path)
            digest.update(path.read_bytes())
        spec = dict(spec, key=f"{os.getpid()}-{time.time_ns()}-{digest.hexdigest()[:16]}")
        if backend == "ray":
            spec["model_bytes"] = [p.read_bytes() for p in paths]
            out = _run_ray(spec, tasks, workers, threads, ray_address, on_result, max_restarts)
        else:
            spec["model_paths"] = [str(p) for p in paths]
            out = _run_processes(spec, tasks, workers, threads, on_result, max_restarts)
    return [out[i] for i in range(len(tasks))]


@contextlib.contextmanager
def _main_not_rerun():
    """Start workers without re-running the caller's script in them.

    ``spawn`` workers re-execute the main script (``__main__.__file__``) unless
    it is guarded by ``if __name__ == "__main__"``; the workers need nothing of
    it (their functions live in this module), so the path is hidden while the
    pool starts its processes.
    """
    main = sys.modules.get("__main__")
    had = main is not None and getattr(main, "__spec__", None) is None and hasattr(main, "__file__")
    if had:
        path = main.__file__
        del main.__file__
    try:
        yield
    finally:
        if had:
            main.__file__ = path


def _run_processes(spec, tasks, workers, threads, on_result, max_restarts) -> dict:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    workers = max(1, int(workers or 1))
    threads = default_threads(workers, "processes") if threads is None else threads
    ctx = multiprocessing.get_context("spawn")
    pending = {t[0]: t for t in tasks}
    done: dict = {}
    deaths = 0
    while pending:
        pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=ctx,
                                   initializer=_init_process_worker, initargs=(spec, threads))
        procs: list = []
        broken = None
        clean = False
        try:
            with _main_not_rerun():  # processes start on submit
                futs = {pool.submit(_process_task, t): i for i, t in pending.items()}
            procs = list((getattr(pool, "_processes", None) or {}).values())
            waiting = set(futs)
            while waiting:
                finished, waiting = wait(waiting, return_when=FIRST_COMPLETED)
                procs = list((getattr(pool, "_processes", None) or {}).values()) or procs
                for f in finished:
                    try:
                        res = f.result()
                    except BrokenProcessPool as exc:
                        broken = exc
                        continue
                    _accept(res, pending, done, on_result)
                if broken is not None:
                    for f in waiting:  # finished before the pool broke: keep them
                        if f.done() and not f.cancelled() and f.exception() is None:
                            _accept(f.result(), pending, done, on_result)
                    break
            clean = broken is None
        finally:
            if clean:
                pool.shutdown(wait=True)
            else:  # Ctrl-C, an error, or a dead worker: stop everything now
                # the pool's processes now (Ctrl-C may come while submit is still starting them, before ``procs``
                # was read: those workers were left to finish their task); shutdown forgets them
                procs = list({id(p): p for p in [*procs, *(getattr(pool, "_processes", None) or {}).values()]}.values())
                pool.shutdown(wait=False, cancel_futures=True)
                for p in procs:
                    if p.is_alive():
                        p.terminate()
                for p in procs:
                    p.join(timeout=5)
        if broken is not None:
            deaths += 1
            if deaths > max_restarts:
                raise WorkerDied(f"worker processes died {deaths} times (killed, or out of memory?); the evaluation gave up "
                                 f"after {max_restarts} fresh pools with {len(pending)} of {len(tasks)} tasks unfinished "
                                 f"(last: {_first_line(broken)}); try fewer workers") from None
    return done


def _accept(res: dict, pending: dict, done: dict, on_result) -> None:
    if "error" in res:
        raise _TaskError(res["row"], res["error"])
    pending.pop(res["index"], None)
    done[res["index"]] = res
    if on_result is not None:
        on_result(res)


class _TaskError(Exception):
    """Bad input found by a worker (the parent turns it into an InputError naming the object)."""

    def __init__(self, row, message):
        super().__init__(message)
        self.row = row
        self.message = message


def _import_ray():
    try:
        import ray
    except ImportError:

        raise InputError("backend 'ray' needs Ray: pip install 'mhdp[ray]'") from None
    return ray


def _ray_endpoint(address: str):
    """``(host, port)`` to probe for a Ray address, or None (``auto``, ``local``: nothing to probe)."""
    a = address.strip()
    if a in ("auto", "local"):
        return None
    form = "expected HOST:PORT, ray://HOST[:PORT], auto or local"
    scheme, sep, rest = a.partition("://")
    if not sep:
        scheme, rest = "", a
    elif scheme != "ray":
        raise InputError(f"Ray address {address!r}: {form}")
    if rest.startswith("["):  # [IPv6]:port
        host, _, port = rest[1:].partition("]")
        port = port[1:] if port.startswith(":") else (None if port else "")
    else:
        host, sep, port = rest.rpartition(":")
        if not sep:
            host, port = rest, ""
    if port == "":
        port = "10001" if scheme == "ray" else None  # Ray client's default port
    if not host or port is None or not port.isdigit() or not 0 < int(port) < 65536 or "/" in host:
        raise InputError(f"Ray address {address!r}: {form}")
    return host, int(port)


def _probe_ray_address(address: str, timeout: float | None = None) -> None:
    """Fail at once (:class:`ClusterError`) when nothing accepts a TCP connection at ``address``."""
    import socket

    end = _ray_endpoint(address)
    if end is None:
        return
    timeout = RAY_CONNECT_TIMEOUT if timeout is None else timeout
    try:
        with socket.create_connection(end, timeout=timeout):
            pass
    except socket.timeout:
        raise ClusterError(f"the Ray cluster at {address}: nothing answered within {timeout:g} s") from None
    except OSError as exc:
        raise ClusterError(f"the Ray cluster at {address}: cannot connect ({exc.strerror or _first_line(exc)})") from None


def _ray_start(ray, workers, threads, address) -> bool:
    """Initialise Ray unless it is: the cluster at ``address``, else a local one of workers x threads CPUs."""
    if ray.is_initialized():
        return False
    if address:
        _probe_ray_address(address)
    kw = {"address": address} if address else {"num_cpus": max(1, int(workers or available_cores())) * threads}
    try:
        ray.init(include_dashboard=False, logging_level="warning", log_to_driver=False, **kw)
    except Exception as exc:  # noqa: BLE001 - Ray's own errors (RuntimeError, ConnectionError, RaySystemError...)
        where = f"connect to the Ray cluster at {address}" if address else "start a local Ray cluster"
        raise ClusterError(f"could not {where}: {type(exc).__name__}: {_first_line(exc)}") from None
    return True


def _ray_failure(ray, exc):
    """A :class:`ClusterError` for Ray's failures of the cluster (a node or worker that died, a lost object), else None.

    An exception raised by the task's own code (``RayTaskError``) is a bug and keeps its traceback.
    """
    errors = getattr(ray, "exceptions", None)
    base = getattr(errors, "RayError", None)
    task = getattr(errors, "RayTaskError", None)
    if not isinstance(base, type) or not isinstance(exc, base) or (isinstance(task, type) and isinstance(exc, task)):
        return None
    return ClusterError(f"the Ray cluster failed during the evaluation: {type(exc).__name__}: {_first_line(exc)}")


@contextlib.contextmanager
def cluster(backend: str = "processes", workers=None, ray_address=None, threads=None):
    """One Ray session around several evaluations (started here unless Ray is initialised; shut down after).

    With ``backend="processes"`` it does nothing. Each :func:`mhdp.protocol.evaluate`
    with ``backend="ray"`` otherwise starts and stops its own local cluster.
    """
    if backend != "ray":
        yield
        return
    ray = _import_ray()
    started = _ray_start(ray, workers, default_threads(1, "ray") if threads is None else int(threads), ray_address)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def _run_ray(spec, tasks, workers, threads, address, on_result, max_retries) -> dict:
    ray = _import_ray()
    threads = default_threads(1, "ray") if threads is None else max(1, int(threads))
    started = _ray_start(ray, workers, threads, address)
    refs: dict = {}
    done: dict = {}
    try:
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1) // threads))
        # a task asks for one CPU per kernel thread (at most what the cluster has, or it would never be scheduled)
        cpus = max(1, min(threads, int(ray.cluster_resources().get("CPU", threads))))
        remote = ray.remote(num_cpus=cpus, max_retries=max_retries)(_ray_task)
        spec_ref = ray.put(spec)
        queue = list(tasks)[::-1]
        in_flight = 2 * max(1, int(workers))  # keep every CPU fed while results travel
        pending = {t[0]: t for t in tasks}
        while queue or refs:
            while queue and len(refs) < in_flight:
                t = queue.pop()
                refs[remote.remote(spec_ref, threads, t)] = t[0]
            ready, _ = ray.wait(list(refs), num_returns=1)
            for r in ready:
                refs.pop(r)
                _accept(ray.get(r), pending, done, on_result)
    except BaseException as exc:
        # on a cluster of our own, shutting it down (finally) stops every worker; cancelling tasks first
        # trips a check in Ray's task manager now and then ("tried to complete task that was not pending")
        if not started:
            for r in refs:
                try:
                    ray.cancel(r, force=True)
                except Exception:  # noqa: BLE001 - already finished or gone
                    pass
        failure = _ray_failure(ray, exc)
        if failure is not None:
            raise failure from None
        raise
    finally:
        if started:
            ray.shutdown()
    return done
