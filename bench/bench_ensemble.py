"""What stable decisions cost in accuracy: one model against an ensemble, on the labelled benchmarks (issue 8).

For each benchmark of ``bench/realdata`` (held-out part by default), fit the library's defaults
(``mhdp.ensemble.fit_ensemble(train, C, random_state=seed)``: the first model is ``MHDP(random_state=seed)``)
and run the simulated protocol (:func:`mhdp.protocol.evaluate`, the weak first view observed, K samples,
accuracy by the category rule, ``reference="labels"``) for three settings:

- ``one``: the first model, :data:`mhdp.decision.DECISION_MC` (the library's default);
- ``one-stable``: the first model, :data:`mhdp.decision.STABLE_MC` (actions within 5% of the best tie);
- ``ens-C``: the C models, ``STABLE_MC`` (the setting whose first actions agree across seeds,
  ``bench_stability.py``).

It prints, per setting, the accuracy and the KL to the full-information posterior after one and two actions for
greedy IG and for ``average`` (the mean over all sets of each size: the expected random choice), the paired
standard error of greedy - average after one action, the share of objects on which the ensemble's first action
differs from the single model's, and greedy's seconds per object against ``one`` in the same run (recognitions
for the scores included; ``bench_stability.py`` times the decision alone). ``average`` is enumerated once, on the
first model, for all settings. Scores are
the first model's for every setting (categories are not aligned across models), so the settings differ only in
their decisions.

Usage::

    PYTHONPATH=src:bench python bench/bench_ensemble.py [--bench digits,mfeat,authors] [--part heldout]
        [--models 4] [--samples 1000] [--objects 100] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

from mhdp.active import RecognitionSettings  # noqa: E402
from mhdp.decision import DECISION_MC, STABLE_MC  # noqa: E402
from mhdp.ensemble import fit_ensemble  # noqa: E402
from mhdp.protocol import evaluate  # noqa: E402
from realdata import BUILDERS  # noqa: E402


def _step(res, method, step):
    r = res[method]
    return r.accuracy[step], r.kl[step], np.asarray(r.accuracy_per_object)[:, step]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bench", default="digits,mfeat,authors")
    p.add_argument("--part", default="heldout", choices=["tune", "heldout"])
    p.add_argument("--models", type=int, default=4, help="models in the ensemble (default 4)")
    p.add_argument("--samples", type=int, default=1000, help="K per recognition (default 1000)")
    p.add_argument("--objects", type=int, default=100, help="test objects at most (a fixed stride; default 100)")
    p.add_argument("--n-iter", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    for name in a.bench.split(","):
        B = BUILDERS[name](a.part)
        t0 = time.perf_counter()
        models = fit_ensemble(B.train, a.models, random_state=a.seed, n_iter=a.n_iter)
        fit_s = time.perf_counter() - t0
        n = B.test.n_objects
        idx = np.arange(n) if a.objects >= n else np.linspace(0, n - 1, a.objects).round().astype(int)
        print(f"\n=== {name} ({a.part}): {B.train.n_objects} train, {idx.size} test objects, first {B.first}; "
              f"{a.models} models fitted in {fit_s:.0f} s (categories {[m.n_categories_ for m in models]})", flush=True)
        settings = {"one": (models[0], DECISION_MC), "one-stable": (models[0], STABLE_MC),
                    f"ens-{a.models}": (models, STABLE_MC)}
        out, secs, first = {}, {}, {}
        # the average over all sets is scored on the first model whatever decides: enumerated once, untimed
        baseline = evaluate(models[0], B.test, [B.first], methods=("average",), settings=RecognitionSettings(n_samples=a.samples),
                            random_state=a.seed, reference="labels", objects=idx.tolist())
        for tag, (model, mc) in settings.items():
            t0 = time.perf_counter()
            res = evaluate(model, B.test, [B.first], methods=("greedy",), settings=RecognitionSettings(n_samples=a.samples),
                           random_state=a.seed, reference="labels", objects=idx.tolist(), mc=mc)
            secs[tag] = (time.perf_counter() - t0) / idx.size
            out[tag] = res
            first[tag] = [s[0] if s else None for s in res["greedy"].sequences]
        base = secs["one"]
        print(f"{'setting':<12}{'acc g1':>8}{'acc r1':>8}{'g-r (SE)':>14}{'acc g2':>8}{'acc r2':>8}"
              f"{'KL g1':>8}{'KL r1':>8}{'KL g2':>8}{'KL r2':>8}{'differs':>9}{'time':>7}")
        for tag, res in out.items():
            g1, kg1, pg1 = _step(res, "greedy", 1)
            r1, kr1, pr1 = _step(baseline, "average", 1)
            g2, kg2, _ = _step(res, "greedy", 2)
            r2, kr2, _ = _step(baseline, "average", 2)
            d = pg1 - pr1
            se = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else float("nan")
            differs = np.mean([x != y for x, y in zip(first[tag], first["one"])])
            print(f"{tag:<12}{g1:8.3f}{r1:8.3f}{100 * (g1 - r1):+8.1f} ({100 * se:.1f}){g2:8.3f}{r2:8.3f}"
                  f"{kg1:8.3f}{kr1:8.3f}{kg2:8.3f}{kr2:8.3f}{differs:9.2f}{secs[tag] / base:6.1f}x", flush=True)


if __name__ == "__main__":
    main()
