"""Sampler throughput and peak memory: mhdp's Gibbs sampler against tomotopy's HDPModel.

Both libraries fit the same synthetic data (``mhdp.datasets.synthetic``, the
paper's Experiment 2 recipe: 20 modalities x 10 bins, 400 features per object)
at several sizes. tomotopy gets the data the way a user would hand it over:
the modalities concatenated into one vocabulary (word id = modality offset +
bin, 200 words), each object one document, its words in a shuffled order.

Throughput is *feature updates per second*: number of features x sweeps /
seconds of the sweeps.

* ``mhdp fit``: wall time of ``MHDP(n_iter=S).fit(dataset)`` -- what a user
  pays, including building the token arrays, the per-sweep log joint
  and the final compaction. The first sweep is also the initialisation (the
  features are seated sequentially).
* ``mhdp kernel``: only the calls of ``mhdp._gibbs.gibbs_sweep`` made by that
  same fit (the module attribute is wrapped with a timer in the worker
  process, so it is the real fit's state, not a re-creation of it).
* ``tomotopy``: ``HDPModel.train(S, workers=1)`` after ``train(0)`` (which
  initialises; its time is in the JSON as ``init_s``). Hyperparameter
  optimisation is switched off (``optim_interval = 0``) because mhdp does not
  resample its concentrations by default.

Hyperparameters are matched: tomotopy ``alpha`` (document -> table DP) =
mhdp ``lam`` = 0.1, ``gamma`` = 1.0 for both, tomotopy ``eta`` = mhdp
``alpha0`` = 2.0 (a symmetric Dirichlet over 200 words for tomotopy, over the
10 bins of each modality for mhdp -- the models differ there, so the number
of categories / topics they reach after S sweeps differs and is reported:
both samplers' per-feature cost grows with it).

Each library x size x repeat runs in a fresh subprocess with
``NUMBA_NUM_THREADS=1`` (and the BLAS/OpenMP thread variables = 1); tomotopy
uses ``workers=1`` -- both single-threaded. numba's kernels are compiled with
``cache=True``; the parent first runs a warm-up child that compiles/caches
them, and every mhdp worker fits a tiny data set before timing so the cached
kernels are loaded.

Peak memory: in the worker, after the imports, the warm-up and generating the
data set (the input, common to both libraries), the current RSS is the
baseline and the kernel's peak-RSS counter is reset (``echo 5 >
/proc/self/clear_refs``); after the run, ``VmHWM`` minus that baseline is the
memory the library needed to fit (its copy of the data, its state, temporaries).
The whole-process peak (``ru_maxrss``) is in the JSON as ``rss_total_mb``.
Without ``clear_refs`` (not Linux) the peak is ``ru_maxrss`` - baseline, which
may be inflated by the warm-up.

Usage::

    PYTHONPATH=src python bench/bench_sampler.py --quick
    PYTHONPATH=src python bench/bench_sampler.py --json bench/sampler.json
    PYTHONPATH=src python bench/bench_sampler.py --sizes 6300 --profile 6300

``--profile N [N ...]`` adds a breakdown of mhdp's time at N objects: fraction of the
fit in the kernel, in the per-sweep log joint and elsewhere; and, within the
kernel, token (table-of-feature) moves vs table (dish) moves, measured on the
same chain by running, before every real sweep, the kernel on a copy of the
state with ``do_tables=False``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ALL_SIZES = (63, 630, 6300, 63000)
QUICK_SIZES = (63, 630)
LAM, GAMMA, ALPHA0 = 0.1, 1.0, 2.0
DATA_SEED, CHAIN_SEED = 20240501, 7


def default_sweeps(n):
    """Timed sweeps per size (so the full bench stays well under 10 minutes)."""
    if n <= 63:
        return 200
    if n <= 630:
        return 50
    if n <= 6300:
        return 20
    return 8


def default_repeats(n):
    return 3 if n <= 6300 else 1


# ----------------------------------------------------------------- worker side
def _status():
    out = {}
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(("VmHWM", "VmRSS")):
                    k, v = line.split(":")
                    out[k] = int(v.split()[0])  # kB
    except OSError:
        pass
    return out


def _maxrss_kb():
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r // 1024 if sys.platform == "darwin" else r


class _Mem:
    """Baseline now; peak over it later."""

    def __init__(self):
        st = _status()
        self.base_kb = st.get("VmRSS", _maxrss_kb())
        self.reset = False
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")
            self.reset = True
        except OSError:
            pass

    def peak(self):
        hwm = _status().get("VmHWM") if self.reset else None
        if hwm is None:
            hwm = _maxrss_kb()
        return {
            "peak_mb": max(hwm - self.base_kb, 0) / 1024.0,
            "baseline_mb": self.base_kb / 1024.0,
            "rss_total_mb": _maxrss_kb() / 1024.0,
            "peak_reset": self.reset,
        }


def _dataset(n):
    from mhdp.datasets import synthetic

    return synthetic(n_objects=n, random_state=DATA_SEED)


def _warmup():
    from mhdp.datasets import synthetic
    from mhdp.model import MHDP

    MHDP(n_iter=2, random_state=0).fit(synthetic(n_objects=21, random_state=0))


class _KernelTimer:
    """Wrap mhdp._gibbs.gibbs_sweep (and _TrainState.log_joint) with timers."""

    def __init__(self, split_tokens=False):
        import numpy as np

        from mhdp import _gibbs, model

        self._np = np
        self._gibbs = _gibbs
        self._model = model
        self.kernel = _gibbs.gibbs_sweep
        self.log_joint = model._TrainState.log_joint
        self.split_tokens = split_tokens
        self.sweep_s = []  # kernel seconds per sweep (restarts after a grow are added)
        self.tok_only_s = []  # token-moves-only seconds per sweep (split_tokens)
        self.lj_s = 0.0
        self.first_call = None  # perf_counter of the first kernel call (end of fit's setup)
        self.last_lj_end = None  # perf_counter at the end of the last log joint (start of the final state)

    def __enter__(self):
        timer = self

        def timed_sweep(*args):
            if timer.split_tokens:
                # order="K": keep the Fortran-ordered dish arrays as they are
                cargs = [a.copy(order="K") if isinstance(a, timer._np.ndarray) else a for a in args]
                cargs[-1] = False
                t0 = time.perf_counter()
                timer.kernel(*cargs)
                dt = time.perf_counter() - t0
                if args[1] == 0:
                    timer.tok_only_s.append(dt)
                else:
                    timer.tok_only_s[-1] += dt
            t0 = time.perf_counter()
            if timer.first_call is None:
                timer.first_call = t0
            r = timer.kernel(*args)
            dt = time.perf_counter() - t0
            if args[1] == 0:  # start_token 0: a new sweep
                timer.sweep_s.append(dt)
            else:
                timer.sweep_s[-1] += dt
            return r

        def timed_lj(st, *a, **k):
            t0 = time.perf_counter()
            r = timer.log_joint(st, *a, **k)
            timer.last_lj_end = time.perf_counter()
            timer.lj_s += timer.last_lj_end - t0
            return r

        self._gibbs.gibbs_sweep = timed_sweep
        self._model._TrainState.log_joint = timed_lj
        return self

    def __exit__(self, *exc):
        self._gibbs.gibbs_sweep = self.kernel
        self._model._TrainState.log_joint = self.log_joint


def work_mhdp(n, sweeps):
    from mhdp.model import MHDP

    _warmup()
    ds = _dataset(n)
    n_feat = int(sum(int(ds.counts[m].sum()) for m in ds.modalities))
    mem = _Mem()
    with _KernelTimer() as kt:
        t0 = time.perf_counter()
        est = MHDP(n_iter=sweeps, random_state=CHAIN_SEED, lam=LAM, gamma=GAMMA, alpha0=ALPHA0).fit(ds)
        t1 = time.perf_counter()
        wall = t1 - t0
    out = {
        "lib": "mhdp",
        "n_objects": n,
        "features": n_feat,
        "sweeps": sweeps,
        "fit_s": wall,
        "kernel_s": float(sum(kt.sweep_s)),
        "kernel_sweep_s": kt.sweep_s,
        "log_joint_s": kt.lj_s,
        "setup_s": kt.first_call - t0,
        "final_s": t1 - kt.last_lj_end,
        "n_topics": int(est.n_categories_),
        "n_tables": int(est.n_tables_),
    }
    out.update(mem.peak())
    return out


def work_tomotopy(n, sweeps):
    import numpy as np
    import tomotopy as tp

    ds = _dataset(n)
    mem = _Mem()
    t0 = time.perf_counter()
    allc = np.concatenate([ds.counts[m] for m in ds.modalities], axis=1)  # word id = offset + bin
    D = allc.shape[1]
    vocab = [str(b) for b in range(D)]
    rng = np.random.default_rng(CHAIN_SEED)
    mdl = tp.HDPModel(initial_k=2, alpha=LAM, gamma=GAMMA, eta=ALPHA0, seed=CHAIN_SEED)
    mdl.optim_interval = 0
    ar = np.arange(D)
    for j in range(allc.shape[0]):
        w = np.repeat(ar, allc[j])
        rng.shuffle(w)
        mdl.add_doc([vocab[b] for b in w])
    t1 = time.perf_counter()
    mdl.train(0, workers=1)
    t2 = time.perf_counter()
    mdl.train(sweeps, workers=1)
    t3 = time.perf_counter()
    out = {
        "lib": "tomotopy",
        "tomotopy_version": tp.__version__,
        "tomotopy_isa": tp.isa,
        "n_objects": n,
        "features": int(mdl.num_words),
        "sweeps": sweeps,
        "load_s": t1 - t0,
        "init_s": t2 - t1,
        "train_s": t3 - t2,
        "n_topics": int(mdl.live_k),
        "n_tables": int(mdl.num_tables),
    }
    out.update(mem.peak())
    return out


def work_profile(n, sweeps):
    """Breakdown of mhdp's time (see the module docstring)."""
    from mhdp.model import MHDP

    _warmup()
    ds = _dataset(n)
    n_feat = int(sum(int(ds.counts[m].sum()) for m in ds.modalities))
    params = dict(n_iter=sweeps, random_state=CHAIN_SEED, lam=LAM, gamma=GAMMA, alpha0=ALPHA0)
    with _KernelTimer() as kt:
        t0 = time.perf_counter()
        MHDP(**params).fit(ds)
        t1 = time.perf_counter()
        wall = t1 - t0
    with _KernelTimer(split_tokens=True) as ks:
        MHDP(**params).fit(ds)
    kern = sum(kt.sweep_s)
    # skip the first sweep (initialisation) in the token/table split
    tot2 = sum(ks.sweep_s[1:])
    tok2 = sum(ks.tok_only_s[1:])
    return {
        "lib": "mhdp-profile",
        "n_objects": n,
        "features": n_feat,
        "sweeps": sweeps,
        "fit_s": wall,
        "kernel_s": kern,
        "log_joint_s": kt.lj_s,
        "other_s": wall - kern - kt.lj_s,
        "setup_s": kt.first_call - t0,
        "final_s": t1 - kt.last_lj_end,
        "frac_kernel": kern / wall,
        "frac_log_joint": kt.lj_s / wall,
        "frac_other": (wall - kern - kt.lj_s) / wall,
        "first_sweep_s": kt.sweep_s[0],
        "later_sweep_median_s": statistics.median(kt.sweep_s[1:]) if len(kt.sweep_s) > 1 else None,
        "split_sweeps": len(ks.sweep_s) - 1,
        "kernel_token_moves_s": tok2,
        "kernel_table_moves_s": tot2 - tok2,
        "frac_kernel_token_moves": tok2 / tot2 if tot2 else None,
        "frac_kernel_table_moves": (tot2 - tok2) / tot2 if tot2 else None,
    }


# ----------------------------------------------------------------- parent side
def _child_env():
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[k] = "1"
    return env


def run_child(kind, n=0, sweeps=0):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, "--n", str(n), "--sweeps", str(sweeps)]
    p = subprocess.run(cmd, env=_child_env(), capture_output=True, text=True)
    if p.returncode != 0:
        sys.stderr.write(p.stderr)
        raise RuntimeError(f"worker {kind} n={n} failed with code {p.returncode}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _mups(features, sweeps, seconds):
    return features * sweeps / seconds / 1e6


def summarise(n, runs_m, runs_t):
    med = statistics.median
    f = runs_m[0]["features"]
    s = runs_m[0]["sweeps"]
    assert runs_t[0]["features"] == f, (runs_t[0]["features"], f)
    row = {
        "n_objects": n,
        "features": f,
        "sweeps": s,
        "repeats": len(runs_m),
        "mhdp_fit_mups": med(_mups(f, s, r["fit_s"]) for r in runs_m),
        "mhdp_kernel_mups": med(_mups(f, s, r["kernel_s"]) for r in runs_m),
        "tomotopy_mups": med(_mups(f, s, r["train_s"]) for r in runs_t),
        "mhdp_peak_mb": med(r["peak_mb"] for r in runs_m),
        "tomotopy_peak_mb": med(r["peak_mb"] for r in runs_t),
        "mhdp_topics": runs_m[0]["n_topics"],
        "tomotopy_topics": runs_t[0]["n_topics"],
        "mhdp_tables": runs_m[0]["n_tables"],
        "tomotopy_tables": runs_t[0]["n_tables"],
    }
    row["mhdp_bytes_per_feature"] = row["mhdp_peak_mb"] * 2**20 / f
    row["tomotopy_bytes_per_feature"] = row["tomotopy_peak_mb"] * 2**20 / f
    row["ratio_fit"] = row["mhdp_fit_mups"] / row["tomotopy_mups"]
    row["ratio_kernel"] = row["mhdp_kernel_mups"] / row["tomotopy_mups"]
    return row


def print_table(rows):
    hdr = (
        f"{'objects':>8} {'features':>11} {'sweeps':>6} {'mhdp fit':>9} {'mhdp kern':>9} {'tomotopy':>9} "
        f"{'fit/tt':>6} {'kern/tt':>7} {'mhdp MB':>8} {'tt MB':>8} {'B/f mhdp':>8} {'B/f tt':>6} {'K mhdp':>6} {'K tt':>5}"
    )
    print("throughput in million feature updates / s (median of repeats); MB = peak RSS over baseline, B/f = bytes per feature")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(
            f"{r['n_objects']:>8} {r['features']:>11,} {r['sweeps']:>6} {r['mhdp_fit_mups']:>9.2f} "
            f"{r['mhdp_kernel_mups']:>9.2f} {r['tomotopy_mups']:>9.2f} {r['ratio_fit']:>6.2f} "
            f"{r['ratio_kernel']:>7.2f} {r['mhdp_peak_mb']:>8.1f} {r['tomotopy_peak_mb']:>8.1f} "
            f"{r['mhdp_bytes_per_feature']:>8.1f} {r['tomotopy_bytes_per_feature']:>6.1f} "
            f"{r['mhdp_topics']:>6} {r['tomotopy_topics']:>5}"
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="*", help=f"numbers of objects (default {ALL_SIZES}; empty: none)")
    ap.add_argument("--quick", action="store_true", help=f"only {QUICK_SIZES}")
    ap.add_argument("--sweeps", type=int, default=0, help="timed sweeps per size (default: 200 / 50 / 20 / 8)")
    ap.add_argument("--repeats", type=int, default=0, help="repeats per size (default: 3, 1 above 6,300 objects)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--profile", type=int, nargs="+", metavar="N", help="also profile mhdp's fit at N objects")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)

    if a.worker:
        fn = {"mhdp": work_mhdp, "tomotopy": work_tomotopy, "profile": work_profile, "warmup": None}[a.worker]
        if fn is None:
            _warmup()
            res = {"ok": True}
        else:
            res = fn(a.n, a.sweeps)
        print(json.dumps(res))
        return 0

    sizes = a.sizes if a.sizes is not None else (QUICK_SIZES if a.quick else ALL_SIZES)
    t_start = time.perf_counter()
    run_child("warmup")  # compile and cache numba's kernels once
    rows, raw = [], []
    for n in sizes:
        s = a.sweeps or default_sweeps(n)
        reps = a.repeats or default_repeats(n)
        rm, rt = [], []
        for _ in range(reps):  # interleaved, each in a fresh process
            rm.append(run_child("mhdp", n, s))
            rt.append(run_child("tomotopy", n, s))
        raw += rm + rt
        row = summarise(n, rm, rt)
        rows.append(row)
        print(
            f"  [{n} objects: mhdp {row['mhdp_fit_mups']:.2f} Mupd/s, tomotopy {row['tomotopy_mups']:.2f} Mupd/s, "
            f"{time.perf_counter() - t_start:.0f} s elapsed]",
            file=sys.stderr,
            flush=True,
        )
    profs = [run_child("profile", n, a.sweeps or default_sweeps(n)) for n in (a.profile or ())]
    if rows:
        print()
        print_table(rows)
    print()
    print("single-threaded: NUMBA_NUM_THREADS=1 for mhdp, train(workers=1) for tomotopy; fresh process per run")
    for prof in profs:
        print()
        print(f"mhdp profile at {prof['n_objects']} objects, {prof['sweeps']} sweeps, fit {prof['fit_s']:.2f} s:")
        print(
            f"  kernel {prof['frac_kernel']:.1%}, log joint {prof['frac_log_joint']:.1%}, "
            f"other {prof['frac_other']:.1%} (setup {prof['setup_s']:.2f} s, final state {prof['final_s']:.2f} s)"
        )
        print(
            f"  within the kernel (sweeps 2..{prof['sweeps']}): token moves {prof['frac_kernel_token_moves']:.1%}, "
            f"table moves {prof['frac_kernel_table_moves']:.1%}"
        )
    total = time.perf_counter() - t_start
    print(f"\ntotal bench time {total:.0f} s")
    if a.json:
        import platform

        meta = {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "threads": "NUMBA_NUM_THREADS=1 / tomotopy workers=1",
            "hyperparameters": {"lam_alpha": LAM, "gamma": GAMMA, "alpha0_eta": ALPHA0},
            "data_seed": DATA_SEED,
            "chain_seed": CHAIN_SEED,
            "memory": "peak_mb = VmHWM after the run (reset by clear_refs at the baseline) - VmRSS at the baseline "
            "(after imports, numba warm-up and generating the data set)",
            "throughput": "features x sweeps / seconds; mhdp fit = wall of MHDP.fit, kernel = gibbs_sweep calls only; "
            "tomotopy = train(sweeps, workers=1) after train(0)",
            "total_seconds": total,
        }
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"meta": meta, "rows": rows, "profile": profs, "runs": raw}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
