"""How much could any per-object choice of the next view gain, from what is known before acting? (issue 8)

For each benchmark the library's defaults are fitted; every test object is recognised from the weak
first view, and for each other view the KL from the full-information posterior and the label-posterior
accuracy after that view are recorded (bench/realdata/harness.py, ``active_perception(per_object=True)``).
Policies compared, after one action:

- random: the mean over the views;
- best fixed view: the one view that is best on average, chosen in hindsight;
- greedy: the library's information gain (``ActivePerception``, calibrated, as in ``evaluate``);
- learnt: a policy fitted on the test objects' own outcomes, cross-fitted (5 folds): a ridge regression of each
  view's KL on what is known after the first view (the label posterior, the entropy of the category posterior,
  every view's predicted IG), then the view with the least predicted KL. It sees the outcomes of the other
  folds, so it is an optimistic bound on what these features can tell, not a method;
- oracle: per object, the best view in hindsight (for each score separately).

If the learnt policy cannot beat the best fixed view, no rule that sees only the first view's posterior and the
predicted gains will: the issue's per-object targets then need a better model, not a better decision rule.

    PYTHONPATH=src:bench python bench/bench_policy_bound.py [--bench cancer,digits,mfeat] [--part heldout]
        [--seeds 0,1,2] [--ap-objects 100]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from realdata import builders
from realdata.candidates import CANDIDATES
from realdata.harness import active_perception, fit_candidate


def learnt_choice(features, kl, n_folds=5, alpha=1.0, seed=0):
    """Cross-fitted choice: per fold, ridge regressions of each view's KL on ``features`` fitted on the other folds."""
    from sklearn.linear_model import Ridge
    from sklearn.model_selection import KFold
    from sklearn.preprocessing import StandardScaler

    n, V = kl.shape
    choice = np.zeros(n, dtype=int)
    for train, test in KFold(n_folds, shuffle=True, random_state=seed).split(features):
        sc = StandardScaler().fit(features[train])
        xt, xs = sc.transform(features[train]), sc.transform(features[test])
        pred = np.column_stack([Ridge(alpha=alpha).fit(xt, kl[train, v]).predict(xs) for v in range(V)])
        choice[test] = np.argmin(pred, axis=1)
    return choice


def policies(obj):
    kl, lacc, pred = obj["kl"], obj["lacc"], obj["pred"]
    n = kl.shape[0]
    rows = np.arange(n)
    feats = np.column_stack([obj["label_post0"], obj["entropy0"], pred])
    picks = {
        "greedy": np.argmax(pred, axis=1),
        "learnt": learnt_choice(feats, kl),
        "best fixed view": np.full(n, int(np.argmin(kl.mean(axis=0)))),
    }
    out = {"random": (float(kl.mean()), float(lacc.mean()))}
    for name, c in picks.items():
        out[name] = (float(kl[rows, c].mean()), float(lacc[rows, c].mean()))
    # the oracle per score: the least KL, and any view that gets the label right
    out["oracle"] = (float(kl.min(axis=1).mean()), float(lacc.max(axis=1).mean()))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench", default="cancer,digits,mfeat")
    ap.add_argument("--part", default="heldout", choices=["tune", "heldout"])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--ap-objects", type=int, default=100)
    ap.add_argument("--n-iter", type=int, default=200)
    ap.add_argument("--samples", type=int, default=1000)
    a = ap.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    cand = CANDIDATES["defaults"]
    t0 = time.perf_counter()
    for name in a.bench.split(","):
        B = getattr(builders, name)(a.part)
        per_seed = []
        for s in seeds:
            fitted = fit_candidate(cand, B.train, a.n_iter, s, authors=name == "authors")
            r = active_perception(fitted, B.train.labels, B.test, B.first, a.ap_objects, a.samples, s, per_object=True)
            per_seed.append(policies(r["objects"]))
            views = r["objects"]["views"]
        print(f"\n=== {name} ({a.part}): first view {B.first}, then one of {', '.join(views)}; "
              f"{min(a.ap_objects, B.test.n_objects)} test objects, seeds {seeds} (mean)")
        print(f"{'policy':<16} {'KL':>7} {'vs random':>10} {'label acc':>10} {'vs random':>10}")
        kl_r = np.mean([p["random"][0] for p in per_seed])
        acc_r = np.mean([p["random"][1] for p in per_seed])
        for pol in ("random", "best fixed view", "greedy", "learnt", "oracle"):
            kl = np.mean([p[pol][0] for p in per_seed])
            acc = np.mean([p[pol][1] for p in per_seed])
            print(f"{pol:<16} {kl:7.3f} {100 * (kl / kl_r - 1):+9.0f}% {acc:10.3f} {100 * (acc - acc_r):+9.1f}pt")
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
