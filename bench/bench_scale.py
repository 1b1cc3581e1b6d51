"""Parallel and distributed evaluation: wall time of one ``evaluate`` against workers and Ray CPUs.

Run ``python bench/bench_scale.py [--objects 150] [--repeats 3] [--samples 1000] [--no-ray] [--json FILE]``.

It fits an MHDP on a synthetic 6-modality set (``mhdp.datasets.synthetic``, 300 objects, 30 features per
modality, 50 sweeps), then times one :func:`mhdp.protocol.evaluate` of greedy + random from ``m1`` on the
first ``--objects`` objects at K = ``--samples``, in these configurations (median of ``--repeats`` runs each;
every run checks that its result is bit for bit the serial one):

* serial (``workers=1``, in this process);
* ``workers=2`` local processes (spawn; process start-up and model load are inside the time);
* Ray with 1 and with 2 CPUs (a local cluster started once per CPU count, outside the time; each task asks
  for one CPU per kernel thread, at most the cluster's CPUs);

each at the *default thread setting* -- numba's own default in every process (all cores: on this 2-core
machine 2 kernel threads per process) -- and with *one kernel thread per process* (``threads=1``).
evaluate's own default for workers is cores // workers threads (here: 1 for workers=2) and 1 for Ray.

Printed per configuration: median wall seconds, speed-up over serial at the default threads, and efficiency
per worker (speed-up / workers), and the mean seconds of one task (one object, both methods) as measured
inside the workers. The machine's load (``uptime``) is printed before and after: other jobs share the cores.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
sys.path.insert(0, str(SRC))  # this checkout's mhdp, also for the spawned workers (they get sys.path)
os.environ["PYTHONPATH"] = str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", "")  # and for Ray's workers

import numba  # noqa: E402

from mhdp.datasets import synthetic  # noqa: E402
from mhdp.model import MHDP  # noqa: E402
from mhdp.active import RecognitionSettings  # noqa: E402
from mhdp.protocol import evaluate  # noqa: E402


def _load() -> str:
    try:
        return Path("/proc/loadavg").read_text().split(" ")[:3].__str__()
    except OSError:  # pragma: no cover
        return "?"


def _doc(res) -> str:
    d = res.to_json()
    d.pop("wall")
    return json.dumps(d, sort_keys=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", type=int, default=150, help="test objects evaluated (default 150)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per configuration (median; default 3)")
    ap.add_argument("--samples", type=int, default=1000, help="posterior samples K (default 1000)")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray configurations")
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = ap.parse_args(argv)

    cores = len(os.sched_getaffinity(0))
    print(f"cores {cores}; numba default threads {numba.config.NUMBA_NUM_THREADS}; load before: {_load()}")
    data = synthetic(300, n_modalities=6, n_features=30, random_state=0)
    model = MHDP(n_iter=50, random_state=0).fit(data)
    objects = list(range(min(args.objects, data.n_objects)))
    kw = dict(settings=RecognitionSettings(n_samples=args.samples), objects=objects, random_state=0)
    methods = ["greedy", "random"]
    nt = numba.config.NUMBA_NUM_THREADS
    evaluate(model, data, ["m1"], methods, **dict(kw, objects=objects[:2]))  # warm-up: kernels from the cache
    reference = None

    def timed(label, workers, **ex):
        nonlocal reference
        walls, task = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = evaluate(model, data, ["m1"], methods, workers=workers, **kw, **ex)
            walls.append(time.perf_counter() - t0)
            task.append(res.wall["task_seconds_mean"])
            doc = _doc(res)
            if reference is None:
                reference = doc
            elif doc != reference:
                raise SystemExit(f"{label}: the result differs from the serial one")
        row = {"config": label, "workers": workers, "threads": ex.get("threads"), "wall_s": statistics.median(walls),
               "walls": walls, "task_s": statistics.median(task), "load": _load()}
        print(f"  {label:<34s} {row['wall_s']:7.1f} s   task {row['task_s']:.3f} s   load {row['load']}", flush=True)
        return row

    print(f"evaluate: {len(objects)} objects x greedy+random, K = {args.samples}, 6 modalities; {args.repeats} repeats")
    rows = [timed(f"serial, {nt} threads (numba default)", 1),
            timed("serial, 1 thread", 1, threads=1),
            timed("2 processes, 1 thread each", 2, threads=1),
            timed(f"2 processes, {nt} threads each", 2, threads=nt)]
    if not args.no_ray:
        try:
            import ray
        except ImportError:
            print("  (Ray not installed: pip install 'mhdp[ray]')")
        else:
            for cpus in (1, 2):
                ray.init(num_cpus=cpus, include_dashboard=False, logging_level="warning", log_to_driver=False)
                try:
                    rows.append(timed(f"Ray {cpus} CPU, 1 thread per task", cpus, backend="ray", threads=1))
                    rows.append(timed(f"Ray {cpus} CPU, {nt} threads per task", cpus, backend="ray", threads=nt))
                finally:
                    ray.shutdown()
    base, base1 = rows[0]["wall_s"], rows[1]["wall_s"]
    print(f"\nload after: {_load()}")
    print("speed-up and efficiency per worker (speed-up / workers) against the serial run at numba's default threads,"
          " and (eff/1t) against the serial run on one thread")
    print(f"{'configuration':<36s}{'wall s':>8s}{'speed-up':>10s}{'eff/worker':>12s}{'eff/1t':>8s}{'task s':>9s}")
    for r in rows:
        sp = base / r["wall_s"]
        r["speedup"] = sp
        r["efficiency"] = sp / r["workers"]
        r["efficiency_vs_1_thread"] = base1 / r["wall_s"] / r["workers"]
        print(f"{r['config']:<36s}{r['wall_s']:8.1f}{sp:10.2f}{r['efficiency']:12.2f}{r['efficiency_vs_1_thread']:8.2f}"
              f"{r['task_s']:9.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"cores": cores, "objects": len(objects), "samples": args.samples,
                                               "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
