"""Parallel and distributed evaluation: the result is bit for bit the serial one, whatever the workers and backend.

Only ``wall`` (timings, backend, workers) may differ. A worker that dies mid-task has its task rerun (the
``MHDP_TEST_CRASH_ONCE`` hook of :mod:`mhdp._parallel` makes one task exit abruptly once); Ctrl-C leaves no worker
behind. The Ray tests skip when Ray is not installed (``pip install 'mhdp[ray]'``).
"""

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from mhdp import _parallel
from mhdp.active import RecognitionSettings
from mhdp.errors import InputError
from mhdp.selection import StopRule
from mhdp.protocol import evaluate

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = [0, 5, 11, 20, 33, 50]
METHODS = ["greedy", "lazy", "random", "best"]
KW = dict(settings=RecognitionSettings(n_samples=200), objects=OBJECTS, seeds=2, random_state=7)


def _doc(res):
    doc = res.to_json()
    wall = doc.pop("wall")
    assert set(wall) >= {"seconds", "workers", "backend"}
    return json.dumps(doc, sort_keys=True, allow_nan=False)


@pytest.fixture(scope="module")
def serial(small_model, small_data):
    return evaluate(small_model, small_data, ["m1"], METHODS, **KW)


def test_serial_setting_threads_changes_nothing(small_model, small_data, serial):
    one = evaluate(small_model, small_data, ["m1"], METHODS, threads=1, **KW)
    assert _doc(one) == _doc(serial) and one.wall["threads"] == 1


def test_processes_identical_to_serial(small_model, small_data, serial):
    par = evaluate(small_model, small_data, ["m1"], METHODS, workers=2, **KW)
    assert par.wall["backend"] == "processes" and par.wall["workers"] == 2 and par.wall["tasks"] == 2 * len(OBJECTS)
    assert _doc(par) == _doc(serial)
    # the per-seed details are really there (not an empty result compared with an empty result)
    assert len(par["greedy"].sequences) == len(OBJECTS) and par["greedy"].kl_sd_over_seeds is not None


def test_processes_identical_with_costs_and_adaptive_mc(small_model, small_data):
    from mhdp.decision import AdaptiveMC

    kw = dict(settings=RecognitionSettings(n_samples=300), objects=OBJECTS[:4], random_state=1, costs={"m2": 3.0, "m3": 1.0, "m4": 2.0, "m5": 1.0},
              stop=StopRule(time_budget=5.0), mc=AdaptiveMC(target_se=0.05, k_min=50))
    a = evaluate(small_model, small_data, ["m1"], ["greedy", "lazy"], **kw)
    b = evaluate(small_model, small_data, ["m1"], ["greedy", "lazy"], workers=3, threads=1, **kw)
    assert _doc(a) == _doc(b)


@pytest.mark.slow
def test_a_killed_worker_has_its_task_rerun(small_model, small_data, serial, tmp_path, monkeypatch):
    marker = tmp_path / "died"
    monkeypatch.setenv(_parallel.CRASH_HOOK, f"3:{marker}")
    par = evaluate(small_model, small_data, ["m1"], METHODS, workers=2, **KW)
    assert marker.exists(), "the test hook did not fire: no worker died"
    assert int(marker.read_text()) != os.getpid()  # it was a worker that died
    assert _doc(par) == _doc(serial)


def test_workers_that_keep_dying_give_up(tmp_path):
    # a worker that cannot even start (its model file is gone) breaks every fresh pool: after max_restarts, give up
    spec = {"key": "k", "model_path": str(tmp_path / "missing.npz"), "counts": {}}
    with pytest.raises(_parallel.WorkerDied, match="2 times"):
        _parallel._run_processes(spec, [(0, 0, 0, 0, True)], 1, 1, None, max_restarts=1)


def test_bad_object_error_names_it_from_a_worker(small_model, small_data):
    from mhdp.data import Dataset

    counts = {m: small_data.counts[m][:3].copy() for m in small_data.modalities}
    counts["m1"][1] = 0  # object 2 lacks the initial modality
    data = Dataset(small_data.modalities, counts, small_data.object_ids[:3])
    for w in (1, 2):
        with pytest.raises(InputError, match=repr(small_data.object_ids[1])):
            evaluate(small_model, data, ["m1"], ["random"], settings=RecognitionSettings(n_samples=100), workers=w, reference=[0, 0, 0])


def test_execution_options_are_checked(small_model, small_data):
    with pytest.raises(InputError, match="backend"):
        evaluate(small_model, small_data, ["m1"], ["random"], settings=RecognitionSettings(n_samples=100), objects=[0], backend="mpi")
    with pytest.raises(InputError, match="workers"):
        evaluate(small_model, small_data, ["m1"], ["random"], settings=RecognitionSettings(n_samples=100), objects=[0], workers=0)
    with pytest.raises(InputError, match="workers=None"):
        evaluate(small_model, small_data, ["m1"], ["random"], settings=RecognitionSettings(n_samples=100), objects=[0], workers=None)


def test_default_threads_share_the_cores():
    cores = _parallel.available_cores()
    for w in (1, 2, 3, 8):
        t = _parallel.default_threads(w, "processes")
        assert t >= 1 and (w * t <= cores or t == 1)
    assert _parallel.default_threads(4, "ray") == 1


_CTRL_C_SCRIPT = """
import sys, time
from mhdp.datasets import synthetic
from mhdp.active import RecognitionSettings
from mhdp.model import MHDP
from mhdp.protocol import evaluate
data = synthetic(n_modalities=5, n_bins=8, n_features=30, random_state=3)
model = MHDP(n_iter=20, random_state=0).fit(data)
print("start", flush=True)
try:
    evaluate(model, data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=2000), seeds=50, workers=2, backend=sys.argv[1])
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(130)
print("finished", flush=True)
"""


def _tagged_pids(tag):
    pids = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            if tag.encode() in (p / "environ").read_bytes():
                pids.append(int(p.name))
        except OSError:
            continue
    return pids


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc to find the workers")
@pytest.mark.parametrize("backend", ["processes", "ray"])
def test_ctrl_c_stops_the_workers(tmp_path, backend):
    if backend == "ray":
        pytest.importorskip("ray", reason="Ray is not installed (pip install 'mhdp[ray]')")
    tag = f"MHDP_TEST_TAG={uuid.uuid4().hex}"
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               MHDP_TEST_TAG=tag.split("=", 1)[1])
    script = tmp_path / "run.py"
    script.write_text(_CTRL_C_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), backend], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "start"
        deadline = time.time() + 120
        while len(_tagged_pids(tag)) < 3 and time.time() < deadline:  # the parent and its two workers (Ray: and more)
            time.sleep(0.2)
        assert len(_tagged_pids(tag)) >= 3, "the workers did not start"
        time.sleep(1.0 if backend == "processes" else 10.0)  # Ray: let the tasks start
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "interrupted" in out, err
    deadline = time.time() + 30
    while _tagged_pids(tag) and time.time() < deadline:
        time.sleep(0.2)
    assert not _tagged_pids(tag), "worker processes survived Ctrl-C"


def test_ctrl_c_while_the_pool_starts_stops_every_worker(small_model, small_data, monkeypatch):
    # the Ctrl-C test above was flaky under load: a Ctrl-C that came while ``submit`` was still starting the workers
    # left them out of the list of processes to terminate (the parent then waited for their tasks at exit)
    import contextlib
    import multiprocessing

    @contextlib.contextmanager
    def interrupted_after_submit():
        yield
        raise KeyboardInterrupt  # as if Ctrl-C came right after the last worker was started

    monkeypatch.setattr(_parallel, "_main_not_rerun", interrupted_after_submit)
    before = set(multiprocessing.active_children())
    with pytest.raises(KeyboardInterrupt):
        evaluate(small_model, small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=2000), seeds=20,
                 workers=2)
    left = [p for p in multiprocessing.active_children() if p not in before and p.is_alive()]
    assert not left, f"workers left running after Ctrl-C: {left}"


# --------------------------------------------------------------------------- Ray


def test_ray_identical_to_serial_even_when_a_worker_dies(small_model, small_data, serial, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'mhdp[ray]')")
    if ray.is_initialized():
        pytest.skip("Ray is initialised already: the crash hook would not reach its workers")
    marker = tmp_path / "died"
    monkeypatch.setenv(_parallel.CRASH_HOOK, f"4:{marker}")  # read by the local cluster's workers
    par = evaluate(small_model, small_data, ["m1"], METHODS, workers=2, backend="ray", **KW)
    assert par.wall["backend"] == "ray"
    assert marker.exists(), "the test hook did not fire: no Ray worker died"
    assert _doc(par) == _doc(serial)
    assert not ray.is_initialized()  # the cluster it started is shut down


def test_ray_missing_is_a_clear_error(small_model, small_data, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(InputError, match="pip install"):
        evaluate(small_model, small_data, ["m1"], ["random"], settings=RecognitionSettings(n_samples=100), objects=[0], backend="ray", workers=1)


# --------------------------------------------------------------------------- information_calibration


CAL_KW = dict(settings=RecognitionSettings(n_samples=150), random_state=7)


def _cal(small_model, data, **kw):
    from mhdp.diagnostics import information_calibration

    return information_calibration(small_model, data, ["m1"], **CAL_KW, **kw)


@pytest.fixture(scope="module")
def cal_serial(small_model, small_data):
    return _cal(small_model, small_data, objects=OBJECTS)


@pytest.mark.parametrize("extra", [dict(workers=2), dict(workers=2, threads=1), dict(workers=3), dict(threads=1)],
                         ids=["2-workers", "2-workers-1-thread", "3-workers", "serial-1-thread"])
def test_calibration_on_workers_identical_to_serial(small_model, small_data, cal_serial, extra):
    par = _cal(small_model, small_data, objects=OBJECTS, **extra)
    assert json.dumps(par, sort_keys=True) == json.dumps(cal_serial, sort_keys=True)
    # a real result, not empty against empty: every action on every object, with labels
    assert all(v["n"] == len(OBJECTS) and v["predicted"] > 0 for v in cal_serial["actions"].values())
    assert cal_serial["accuracy_before"] is not None and cal_serial["top_agreement"] is not None


def test_calibration_object_seed_does_not_depend_on_the_other_objects(small_model, small_data, cal_serial):
    # object j's seed is derived from the run's seed and j alone: alone or beside others, it gives the same numbers
    alone = [_cal(small_model, small_data, objects=[j]) for j in (5, 11)]
    both = _cal(small_model, small_data, objects=[5, 11])
    for a, v in both["actions"].items():
        assert v["predicted"] == np.mean([r["actions"][a]["predicted"] for r in alone])
        assert v["realised"] == np.mean([r["actions"][a]["realised"] for r in alone])
    rev = _cal(small_model, small_data, objects=OBJECTS[::-1], workers=2)
    assert rev["objects"] == cal_serial["objects"][::-1]
    for a, v in rev["actions"].items():  # the same per-object values, summed in another order
        assert v["predicted"] == pytest.approx(cal_serial["actions"][a]["predicted"], rel=1e-12)


def test_calibration_bad_object_error_names_it_from_a_worker(small_model, small_data):
    from mhdp.data import Dataset

    counts = {m: small_data.counts[m][:4].copy() for m in small_data.modalities}
    counts["m1"][2] = 0  # object 2 has no m1 histogram to start from
    data = Dataset(small_data.modalities, counts, small_data.object_ids[:4], small_data.labels[:4])
    for w in (1, 2):
        with pytest.raises(InputError, match=f"test object {small_data.object_ids[2]!r}: modality 'm1' has not been observed"):
            _cal(small_model, data, workers=w)


@pytest.mark.parametrize("kw, message", [
    (dict(workers=0), "workers"),
    (dict(workers=None), "workers=None"),
    (dict(backend="mpi"), "backend"),
    (dict(threads=0), "threads"),
])
def test_calibration_execution_options_are_checked(small_model, small_data, kw, message):
    with pytest.raises(InputError, match=message):
        _cal(small_model, small_data, objects=[0], **kw)


# --------------------------------------------------------------------------- CLI and experiments


@pytest.fixture(scope="module")
def cli_files(tmp_path_factory, small_data):
    from mhdp.cli import main

    d = tmp_path_factory.mktemp("data")
    for m in small_data.modalities:
        np.savetxt(d / f"{m}.csv", small_data.counts[m], fmt="%d", delimiter=",")
    np.savetxt(d / "labels.csv", small_data.labels, fmt="%d")
    test = tmp_path_factory.mktemp("test")
    for m in small_data.modalities:
        np.savetxt(test / f"{m}.csv", small_data.counts[m][OBJECTS], fmt="%d", delimiter=",")
    np.savetxt(test / "labels.csv", small_data.labels[OBJECTS], fmt="%d")
    model = tmp_path_factory.mktemp("model") / "m.npz"
    assert main(["fit", str(d), "-o", str(model), "--iterations", "40", "-q"]) == 0
    return model, test


@pytest.mark.slow
def test_cli_evaluate_workers_same_json(cli_files, tmp_path):
    from mhdp.cli import main

    model, test = cli_files
    docs = []
    for extra in ([], ["--workers", "2"], ["--workers", "2", "--threads", "1"]):
        out = tmp_path / f"ev{len(docs)}.json"
        assert main(["evaluate", str(model), str(test), "--observed", "m1", "--methods", "greedy,random", "--samples", "150",
                     "--seeds", "2", "--seed", "4", "--json", str(out), "-q", *extra]) == 0
        doc = json.loads(out.read_text())
        docs.append((doc.pop("wall"), doc))
    assert docs[0][0]["backend"] == "serial" and docs[1][0]["workers"] == 2 and docs[2][0]["threads"] == 1
    assert docs[0][1] == docs[1][1] == docs[2][1]
    assert len(docs[0][1]["greedy"]["sequences"]) == len(OBJECTS)


def test_cli_calibration_workers_same_json(cli_files, tmp_path):
    from mhdp.cli import main

    model, test = cli_files
    texts = []
    for extra in ([], ["--workers", "2"], ["--workers", "2", "--threads", "1"]):
        out = tmp_path / f"cal{len(texts)}.json"
        assert main(["calibration", str(model), str(test), "--observed", "m1", "--samples", "120", "--seed", "4",
                     "--json", str(out), "-q", *extra]) == 0
        texts.append(out.read_text())
    assert texts[0] == texts[1] == texts[2]  # the bytes of the JSON
    doc = json.loads(texts[0])
    assert len(doc["objects"]) == len(OBJECTS) and all(v["n"] == len(OBJECTS) for v in doc["actions"].values())


def test_cli_workers_and_ray_reach_the_experiments(monkeypatch, tmp_path):
    from mhdp import cli, experiments

    seen = {}

    def fake(name):
        def run(*args, **kw):
            seen[name] = kw
            return {"report": ""}
        return run

    for name in ("exp1", "exp2", "bundled"):
        monkeypatch.setattr(experiments, name, fake(name))
    monkeypatch.setattr(experiments, "_exp1_report", lambda res: "")
    monkeypatch.setattr(experiments, "_exp2_report", lambda res: "")
    assert cli.main(["reproduce", "exp2", "-o", str(tmp_path), "--workers", "3", "-q"]) == 0
    assert seen["exp2"]["workers"] == 3 and seen["exp2"]["backend"] == "processes"
    assert cli.main(["reproduce", "exp1", "--data", str(tmp_path), "-o", str(tmp_path), "-q"]) == 0
    assert seen["exp1"]["workers"] == 1 and seen["exp1"]["backend"] == "processes"
    monkeypatch.setattr(_parallel, "cluster", lambda **kw: __import__("contextlib").nullcontext())
    assert cli.main(["reproduce", "bundled", "-o", str(tmp_path), "--ray=ray://head:10001", "--threads", "2", "-q"]) == 0
    assert seen["bundled"] == {**seen["bundled"], "backend": "ray", "ray_address": "ray://head:10001", "workers": None,
                               "threads": 2}
    args = cli.build_parser().parse_args(["evaluate", "m.npz", "t", "--observed", "m1", "--ray"])
    assert cli._execution(args) == {"workers": None, "backend": "ray", "ray_address": None, "threads": None}


@pytest.mark.slow
def test_exp2_with_workers_same_results(tmp_path):
    from mhdp.experiments import exp2

    kw = dict(seeds=1, n_samples=100, n_iter=15, progress=False, objects=[0, 9, 50], figures=False)
    a = exp2(tmp_path / "a", **kw)
    b = exp2(tmp_path / "b", workers=2, **kw)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert (tmp_path / "a" / "results.json").read_text() == (tmp_path / "b" / "results.json").read_text()
