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
* ``mhdp kernel``: only the sweeps of that same fit, i.e. the calls of the
  sampler driver ``mhdp._gibbs.TrainState.sweep`` (the method is wrapped with
  a timer in the worker process, so it is the real fit's state, not a
  re-creation of it).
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
The bytes of the sampler state's arrays after the last sweep (``state_bytes``, a
lower bound of the peak that does not depend on the allocator) are printed per feature.
Without ``clear_refs`` (not Linux) the peak is ``ru_maxrss`` - baseline, which
may be inflated by the warm-up.

Usage::

    PYTHONPATH=src python bench/bench_sampler.py --quick
    PYTHONPATH=src python bench/bench_sampler.py --json bench/sampler.json
    PYTHONPATH=src python bench/bench_sampler.py --sizes 6300 --profile 6300
    PYTHONPATH=src python bench/bench_sampler.py --sizes 630 6300 --baseline-src ../old/src

``--profile N [N ...]`` adds a breakdown of mhdp's time at N objects: fraction of the
fit in the kernel, in the per-sweep log joint and elsewhere; and, within the
kernel, token (table-of-feature) moves vs table (dish) moves, measured on the
same chain by running, before every real sweep, ``TrainState.sweep`` on a copy
of the state (and of the generator) with ``do_tables=False``.

``--baseline-src DIR`` also times the ``mhdp`` package found in ``DIR`` (e.g.
``src/`` of an older checkout), its runs interleaved with this tree's, and
prints the ratio of the medians: how a change moved the throughput. tomotopy
is skipped (with a note) when it is not installed.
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
    """Time the sampler driver ``mhdp._gibbs.TrainState.sweep`` (and ``TrainState.log_joint``).

    The two methods are wrapped by name for the duration of a fit, so the
    timings are those of the real fit's state. ``split_tokens=True`` also runs,
    before every real sweep, the token moves alone (``do_tables=False``) on a
    copy of the state with a copy of the generator, to split the kernel's time
    into token and table moves.

    A tree from before the ``TrainState`` driver (``--src`` of an old
    checkout, for comparisons) has no such methods: there every call of
    ``mhdp._gibbs.gibbs_sweep`` is timed as a whole (``legacy``), which gives
    the kernel total but no per-sweep split.
    """

    def __init__(self, split_tokens=False):
        from mhdp import _gibbs

        self._gibbs = _gibbs
        self.state_cls = getattr(_gibbs, "TrainState", None)
        self.legacy = self.state_cls is None or not hasattr(self.state_cls, "sweep")
        if self.legacy and split_tokens:
            raise RuntimeError("--profile needs a tree with mhdp._gibbs.TrainState.sweep")
        self.split_tokens = split_tokens
        self.sweep_s = []  # kernel seconds per sweep (restarts after a grow included)
        self.sweep_cpu_s = []  # the same in process CPU time (less sensitive to other load on the machine)
        self.tok_only_s = []  # token-moves-only seconds per sweep (split_tokens)
        self.lj_s = 0.0
        self.first_call = None  # perf_counter of the first sweep (end of fit's setup)
        self.last_end = None  # perf_counter at the end of the last sweep / log joint (start of the final state)
        self.state_bytes = None  # bytes of the state's arrays after the last sweep (not in a legacy tree)

    def __enter__(self):
        timer = self
        if self.legacy:
            self._orig = ("gibbs_sweep", self._gibbs, self._gibbs.gibbs_sweep)
            kernel = self._gibbs.gibbs_sweep

            def timed_kernel(*args):
                c0, t0 = time.process_time(), time.perf_counter()
                if timer.first_call is None:
                    timer.first_call = t0
                r = kernel(*args)
                timer.last_end = time.perf_counter()
                timer.sweep_s.append(timer.last_end - t0)
                timer.sweep_cpu_s.append(time.process_time() - c0)
                return r

            self._gibbs.gibbs_sweep = timed_kernel
            return self
        import copy

        cls = self.state_cls
        sweep, log_joint = cls.sweep, cls.log_joint
        self._orig_methods = (sweep, log_joint)

        def timed_sweep(st, rng, lam, gamma, **kw):
            if timer.split_tokens:
                shadow, rng2 = st.copy(), copy.deepcopy(rng)
                t0 = time.perf_counter()
                sweep(shadow, rng2, lam, gamma, do_tables=False)
                timer.tok_only_s.append(time.perf_counter() - t0)
            c0, t0 = time.process_time(), time.perf_counter()
            if timer.first_call is None:
                timer.first_call = t0
            r = sweep(st, rng, lam, gamma, **kw)
            timer.last_end = time.perf_counter()
            timer.state_bytes = sum(v.nbytes for v in vars(st).values() if hasattr(v, "nbytes"))
            timer.sweep_s.append(timer.last_end - t0)
            timer.sweep_cpu_s.append(time.process_time() - c0)
            return r

        def timed_lj(st, *a, **k):
            t0 = time.perf_counter()
            r = log_joint(st, *a, **k)
            timer.last_end = time.perf_counter()
            timer.lj_s += timer.last_end - t0
            return r

        cls.sweep, cls.log_joint = timed_sweep, timed_lj
        return self

    def __exit__(self, *exc):
        if self.legacy:
            self._gibbs.gibbs_sweep = self._orig[2]
        else:
            self.state_cls.sweep, self.state_cls.log_joint = self._orig_methods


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
        "kernel_cpu_s": float(sum(kt.sweep_cpu_s)),
        "log_joint_s": kt.lj_s,
        "setup_s": kt.first_call - t0,
        "final_s": t1 - kt.last_end,
        "legacy_timer": kt.legacy,
        "n_topics": int(est.n_categories_),
        "n_tables": int(est.n_tables_),
        "state_bytes": kt.state_bytes,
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
        "final_s": t1 - kt.last_end,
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
_HERE_SRC = Path(__file__).resolve().parents[1] / "src"


def _child_env(src=None):
    env = dict(os.environ)
    src = str(src or _HERE_SRC)
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[k] = "1"
    return env


def run_child(kind, n=0, sweeps=0, src=None):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, "--n", str(n), "--sweeps", str(sweeps)]
    p = subprocess.run(cmd, env=_child_env(src), capture_output=True, text=True)
    if p.returncode != 0:
        sys.stderr.write(p.stderr)
        raise RuntimeError(f"worker {kind} n={n} failed with code {p.returncode}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _have_tomotopy():
    p = subprocess.run([sys.executable, "-c", "import tomotopy"], capture_output=True)
    return p.returncode == 0


def _mups(features, sweeps, seconds):
    return features * sweeps / seconds / 1e6


def summarise(n, runs_m, runs_t, runs_b=()):
    """One row of medians; ``runs_t`` (tomotopy) and ``runs_b`` (baseline tree) may be empty."""
    med = statistics.median
    f = runs_m[0]["features"]
    s = runs_m[0]["sweeps"]
    row = {
        "n_objects": n,
        "features": f,
        "sweeps": s,
        "repeats": len(runs_m),
        "mhdp_fit_mups": med(_mups(f, s, r["fit_s"]) for r in runs_m),
        "mhdp_kernel_mups": med(_mups(f, s, r["kernel_s"]) for r in runs_m),
        "mhdp_peak_mb": med(r["peak_mb"] for r in runs_m),
        "mhdp_topics": runs_m[0]["n_topics"],
        "mhdp_tables": runs_m[0]["n_tables"],
        "mhdp_state_bytes_per_feature": (runs_m[0]["state_bytes"] / f if runs_m[0].get("state_bytes") else None),
    }
    row["mhdp_bytes_per_feature"] = row["mhdp_peak_mb"] * 2**20 / f
    if runs_t:
        assert runs_t[0]["features"] == f, (runs_t[0]["features"], f)
        row.update({
            "tomotopy_mups": med(_mups(f, s, r["train_s"]) for r in runs_t),
            "tomotopy_peak_mb": med(r["peak_mb"] for r in runs_t),
            "tomotopy_topics": runs_t[0]["n_topics"],
            "tomotopy_tables": runs_t[0]["n_tables"],
        })
        row["tomotopy_bytes_per_feature"] = row["tomotopy_peak_mb"] * 2**20 / f
        row["ratio_fit"] = row["mhdp_fit_mups"] / row["tomotopy_mups"]
        row["ratio_kernel"] = row["mhdp_kernel_mups"] / row["tomotopy_mups"]
    if runs_b:
        row["baseline_fit_mups"] = med(_mups(f, s, r["fit_s"]) for r in runs_b)
        row["baseline_kernel_mups"] = med(_mups(f, s, r["kernel_s"]) for r in runs_b)
        row["baseline_topics"] = runs_b[0]["n_topics"]
        row["vs_baseline_fit"] = row["mhdp_fit_mups"] / row["baseline_fit_mups"]
        row["vs_baseline_kernel"] = row["mhdp_kernel_mups"] / row["baseline_kernel_mups"]
        row["baseline_kernel_cpu_mups"] = med(_mups(f, s, r["kernel_cpu_s"]) for r in runs_b)
        row["mhdp_kernel_cpu_mups"] = med(_mups(f, s, r["kernel_cpu_s"]) for r in runs_m)
        row["vs_baseline_kernel_cpu"] = row["mhdp_kernel_cpu_mups"] / row["baseline_kernel_cpu_mups"]
        row["baseline_peak_mb"] = med(r["peak_mb"] for r in runs_b)
        row["baseline_bytes_per_feature"] = row["baseline_peak_mb"] * 2**20 / f
    return row


def print_table(rows):
    print("throughput in million feature updates / s (median of repeats); MB = peak RSS over baseline, B/f = bytes per feature")
    if rows and "tomotopy_mups" in rows[0]:
        hdr = (
            f"{'objects':>8} {'features':>11} {'sweeps':>6} {'mhdp fit':>9} {'mhdp kern':>9} {'tomotopy':>9} "
            f"{'fit/tt':>6} {'kern/tt':>7} {'mhdp MB':>8} {'tt MB':>8} {'B/f mhdp':>8} {'B/f tt':>6} {'K mhdp':>6} {'K tt':>5}"
        )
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
    else:
        hdr = f"{'objects':>8} {'features':>11} {'sweeps':>6} {'mhdp fit':>9} {'mhdp kern':>9} {'mhdp MB':>8} {'B/f mhdp':>8} {'K mhdp':>6}"
        print(hdr + "   (tomotopy not installed: not run)")
        print("-" * len(hdr))
        for r in rows:
            print(
                f"{r['n_objects']:>8} {r['features']:>11,} {r['sweeps']:>6} {r['mhdp_fit_mups']:>9.2f} "
                f"{r['mhdp_kernel_mups']:>9.2f} {r['mhdp_peak_mb']:>8.1f} {r['mhdp_bytes_per_feature']:>8.1f} "
                f"{r['mhdp_topics']:>6}"
            )
    if rows and "baseline_fit_mups" in rows[0]:
        print()
        print("against the baseline tree (--baseline-src), same runs interleaved; ratio = this tree / baseline")
        print("(kernel cpu: the sweeps' process CPU time, less sensitive to other load than the wall clock)")
        hdr = (f"{'objects':>8} {'fit base':>9} {'fit this':>9} {'ratio':>6} {'kern base':>9} {'kern this':>9} {'ratio':>6} "
               f"{'cpu base':>9} {'cpu this':>9} {'ratio':>6} {'K base':>6} {'K this':>6} {'B/f base':>8} {'B/f this':>8}")
        print(hdr)
        print("-" * len(hdr))
        for r in rows:
            print(
                f"{r['n_objects']:>8} {r['baseline_fit_mups']:>9.3f} {r['mhdp_fit_mups']:>9.3f} {r['vs_baseline_fit']:>6.3f} "
                f"{r['baseline_kernel_mups']:>9.3f} {r['mhdp_kernel_mups']:>9.3f} {r['vs_baseline_kernel']:>6.3f} "
                f"{r['baseline_kernel_cpu_mups']:>9.3f} {r['mhdp_kernel_cpu_mups']:>9.3f} {r['vs_baseline_kernel_cpu']:>6.3f} "
                f"{r['baseline_topics']:>6} {r['mhdp_topics']:>6} {r['baseline_bytes_per_feature']:>8.1f} "
                f"{r['mhdp_bytes_per_feature']:>8.1f}"
            )
    if rows and rows[0].get("mhdp_state_bytes_per_feature"):
        print()
        print("sampler state after the last sweep (TrainState's arrays), bytes per feature: "
              + ", ".join(f"{r['n_objects']} objects {r['mhdp_state_bytes_per_feature']:.2f}" for r in rows
                          if r.get("mhdp_state_bytes_per_feature")))


def _print_profile(prof):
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="*", help=f"numbers of objects (default {ALL_SIZES}; empty: none)")
    ap.add_argument("--quick", action="store_true", help=f"only {QUICK_SIZES}")
    ap.add_argument("--sweeps", type=int, default=0, help="timed sweeps per size (default: 200 / 50 / 20 / 8)")
    ap.add_argument("--repeats", type=int, default=0, help="repeats per size (default: 3, 1 above 6,300 objects)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--profile", type=int, nargs="+", metavar="N", help="also profile mhdp's fit at N objects")
    ap.add_argument("--baseline-src", type=Path, metavar="DIR",
                    help="also time the mhdp package in DIR (an older tree's src/), interleaved with this one")
    ap.add_argument("--no-tomotopy", action="store_true", help="do not run tomotopy (skipped anyway when not installed)")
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
    with_tt = not a.no_tomotopy and _have_tomotopy()
    if not with_tt and not a.no_tomotopy:
        print("tomotopy is not installed: timing mhdp only", file=sys.stderr)
    base = a.baseline_src.resolve() if a.baseline_src else None
    t_start = time.perf_counter()
    run_child("warmup")  # compile and cache numba's kernels once
    if base is not None:
        run_child("warmup", src=base)
    rows, raw = [], []
    for n in sizes:
        s = a.sweeps or default_sweeps(n)
        reps = a.repeats or default_repeats(n)
        rm, rt, rb = [], [], []
        for _ in range(reps):  # interleaved, each in a fresh process
            if base is not None:
                rb.append(dict(run_child("mhdp", n, s, src=base), tree=str(base)))
            rm.append(run_child("mhdp", n, s))
            if with_tt:
                rt.append(run_child("tomotopy", n, s))
        raw += rm + rt + rb
        row = summarise(n, rm, rt, rb)
        rows.append(row)
        msg = f"  [{n} objects: mhdp {row['mhdp_fit_mups']:.2f} Mupd/s"
        if with_tt:
            msg += f", tomotopy {row['tomotopy_mups']:.2f} Mupd/s"
        if base is not None:
            msg += f", baseline tree {row['baseline_fit_mups']:.2f} Mupd/s"
        print(msg + f", {time.perf_counter() - t_start:.0f} s elapsed]", file=sys.stderr, flush=True)
    profs = [run_child("profile", n, a.sweeps or default_sweeps(n)) for n in (a.profile or ())]
    if rows:
        print()
        print_table(rows)
    print()
    print("single-threaded: NUMBA_NUM_THREADS=1 for mhdp, train(workers=1) for tomotopy; fresh process per run")
    for prof in profs:
        _print_profile(prof)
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
            "baseline_src": None if base is None else str(base),
            "memory": "peak_mb = VmHWM after the run (reset by clear_refs at the baseline) - VmRSS at the baseline "
            "(after imports, numba warm-up and generating the data set)",
            "throughput": "features x sweeps / seconds; mhdp fit = wall of MHDP.fit, kernel = TrainState.sweep calls "
            "only; tomotopy = train(sweeps, workers=1) after train(0)",
            "total_seconds": total,
        }
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"meta": meta, "rows": rows, "profile": profs, "runs": raw}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
