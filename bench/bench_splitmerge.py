"""What the split-merge moves cost and buy: MHDP(split_merge=N) against Gibbs moves only, in the same run.

For each data set, fits with ``split_merge=0`` and ``split_merge=N`` (the same seeds, the same other
settings: the library's defaults otherwise) and prints, per setting, the median wall time of a fit, its
ratio to Gibbs-only, the mean final log joint, the categories and (where there are labels) the adjusted
Rand index against them. Data: the Experiment 2 recipe at 630 objects (labels: the 21 classes; pure ones
scored), and the labelled benchmarks of ``bench/realdata`` (tune part) where available.

    PYTHONPATH=src:bench python bench/bench_splitmerge.py [--proposals 20] [--seeds 3] [--iterations 100]
        [--data synthetic,mfeat,digits,authors]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
from sklearn.metrics import adjusted_rand_score  # noqa: E402

from mhdp.datasets import synthetic  # noqa: E402
from mhdp.model import MHDP  # noqa: E402


def _data(name):
    if name == "synthetic":
        ds = synthetic(n_objects=630, random_state=0)
        return ds, ds.labels < 14
    from realdata import BUILDERS

    ds = BUILDERS[name]("tune").train
    return ds, np.ones(ds.n_objects, dtype=bool)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--proposals", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--data", default="synthetic,mfeat,digits,authors")
    a = ap.parse_args(argv)
    MHDP(n_iter=2, split_merge=2, random_state=0).fit(synthetic(n_objects=21, random_state=0))  # compile
    print(f"{a.iterations} sweeps, seeds 0..{a.seeds - 1}; medians of wall time; ARI against the labels")
    print(f"{'data':<10}{'split_merge':>12}{'fit s':>8}{'ratio':>7}{'log joint':>14}{'C':>6}{'ARI':>7}")
    for name in a.data.split(","):
        try:
            ds, score = _data(name)
        except (ImportError, OSError, ValueError) as e:
            print(f"{name:<10} skipped: {e}")
            continue
        base = None
        for n in (0, a.proposals):
            secs, lj, cats, aris = [], [], [], []
            for s in range(a.seeds):
                t0 = time.perf_counter()
                m = MHDP(n_iter=a.iterations, split_merge=n, random_state=s).fit(ds)
                secs.append(time.perf_counter() - t0)
                lj.append(float(m.log_joint_[-1]))
                cats.append(m.n_categories_)
                if ds.labels is not None:
                    aris.append(adjusted_rand_score(ds.labels[score], m.training_argmax_[score]))
            med = float(np.median(secs))
            base = med if base is None else base
            ari = f"{np.mean(aris):7.3f}" if aris else "      -"
            print(f"{name:<10}{n:>12d}{med:8.2f}{med / base:7.2f}{np.mean(lj):14.0f}{np.mean(cats):6.1f}{ari}", flush=True)


if __name__ == "__main__":
    main()
