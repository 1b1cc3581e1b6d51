"""What could the greedy information gain reach if the categories *were* the labels? (issue 8)

``bench_policy_bound.py`` bounds what a per-object choice of the next view could gain from what the
fitted MHDP knows before acting. This script removes the other source of error, the categories found
without labels: a supervised model of the same family, one category per label, decides. Per view it is a
naive Bayes of the MHDP's emission kind (one Dirichlet(1)-categorical per label; per variable for a view
of one feature per variable, ``mhdp._balance.one_per_variable``), with the features of a view counting
``tau_v`` times each (a tempered likelihood). Two variants:

- ``plain``: tau = 1 (the model's independence assumption taken as it is);
- ``tempered``: tau per view by coordinate ascent (grid 1e-3 .. 1) on the leave-one-out log score of the
  training labels from all views. Correlated measurements in a view (wine's phenols, cancer's ten
  measurements of one nucleus) make the independent-feature likelihood overconfident; the leave-one-out
  score counts them down.

After the weak first view, each other view's information gain about the label,
E_{l ~ p0, x ~ view | l}[KL(p(l | first, x) || p0)], is estimated by Monte Carlo (4,000 draws, common
random numbers; a count view draws its training objects' median number of features), and greedy takes the
largest. Reported per part, over ``--splits`` (train / test draws of the part; seed 0 is the benchmark's own
split), on the test objects: label accuracy after the first view and one more for greedy, random (the mean
over views), the best fixed view in hindsight and the per-object oracle, and after all views; greedy −
random with its paired standard error over (split, object) pairs.

If even this model, which knows the labels, does not put greedy 3 points above random, the benchmark lacks
the headroom for the issue's target, whatever the unsupervised model does.

    PYTHONPATH=src:bench python bench/bench_supervised_bound.py [--bench wine,cancer,digits,mfeat]
        [--part heldout] [--splits 0,1,2,3,4,5]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from mhdp._balance import one_per_variable
from realdata import builders

TAU_GRID = np.exp(np.linspace(np.log(1e-3), 0.0, 16))
N_DRAWS = 4000


class ViewNB:
    """One view's per-label Dirichlet(a)-categorical emissions (per variable block for a quantile view)."""

    def __init__(self, x, y, n_labels, a=1.0):
        x = np.asarray(x, dtype=np.float64)
        self.blocks = one_per_variable(x) or 1
        self.b = x.shape[1] // self.blocks
        self.a = a
        self.x, self.y = x, y
        self.pooled = np.stack([x[y == l].sum(axis=0) for l in range(n_labels)])  # (L, d)
        self.log_theta = self._log_theta(self.pooled)
        tot = x.sum(axis=1)
        self.n_virtual = int(np.median(tot[tot > 0]))

    def _log_theta(self, pooled):
        c = pooled.reshape(pooled.shape[:-1] + (self.blocks, self.b)) + self.a
        return np.log(c / c.sum(axis=-1, keepdims=True)).reshape(pooled.shape)

    def loglik(self, x):
        """(n, L): sum of the features' log emissions under each label."""
        return np.asarray(x, dtype=np.float64) @ self.log_theta.T

    def loo_loglik(self):
        """(J, L) for the training objects, each left out of its own label's counts."""
        ll = self.loglik(self.x)
        own = self._log_theta(self.pooled[self.y] - self.x)  # (J, d): each object's label without it
        ll[np.arange(len(self.y)), self.y] = np.sum(self.x * own, axis=1)
        return ll

    def draw(self, labels, rng):
        """Virtual observations of this view, one per label in ``labels``: (n, d) counts."""
        theta = np.exp(self.log_theta)
        n, d = len(labels), theta.shape[1]
        out = np.zeros((n, d))
        if self.blocks > 1:  # one feature per variable block
            th = theta[labels].reshape(n, self.blocks, self.b)
            u = rng.random((n, self.blocks, 1))
            k = np.minimum((u > np.cumsum(th, axis=2)).sum(axis=2), self.b - 1)
            rows = np.repeat(np.arange(n), self.blocks)
            out[rows, (np.arange(self.blocks) * self.b + k).ravel()] = 1.0
            return out
        for l in np.unique(labels):
            sel = np.flatnonzero(labels == l)
            out[sel] = rng.multinomial(self.n_virtual, theta[l] / theta[l].sum(), size=sel.size)
        return out


def _log_softmax(z):
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


def fit_tau(loo, log_prior, y, views):
    """Per view, the tau of TAU_GRID with the best leave-one-out log score of the labels (coordinate ascent)."""
    tau = {v: 1.0 for v in views}

    def score(t):
        lp = _log_softmax(log_prior + sum(t[v] * loo[v] for v in views))
        return float(lp[np.arange(len(y)), y].sum())

    for _ in range(3):
        for v in views:
            tau[v] = float(max(TAU_GRID, key=lambda s: score({**tau, v: s})))
    return tau


def info_gain(log_p0, nb: ViewNB, tau, rng):
    """E_{l ~ p0, x ~ view | l} KL(p(. | x) || p0), by Monte Carlo."""
    p0 = np.exp(log_p0)
    labels = rng.choice(len(p0), size=N_DRAWS, p=p0 / p0.sum())
    lp = _log_softmax(log_p0 + tau * nb.loglik(nb.draw(labels, rng)))
    return float(np.mean(np.sum(np.exp(lp) * (lp - log_p0), axis=1)))


def run_split(bench, part, split, seed=0):
    b = getattr(builders, bench)(part=part, seed=split)
    tr, te = b.train, b.test
    y = np.asarray(tr.labels)
    n_labels = int(y.max()) + 1
    views = list(tr.modalities)
    cands = [v for v in views if v != b.first]
    nb = {v: ViewNB(tr.counts[v], y, n_labels) for v in views}
    freq = np.bincount(y, minlength=n_labels).astype(np.float64)
    log_prior = np.log((freq + 1.0) / (freq.sum() + n_labels))
    # leave-one-out prior too: each object out of its own label's count
    loo_prior = np.log((freq[None, :] + 1.0 - np.eye(n_labels)[y]) / (freq.sum() + n_labels - 1.0))
    loo = {v: nb[v].loo_loglik() for v in views}
    taus = {"plain": {v: 1.0 for v in views}, "tempered": fit_tau(loo, loo_prior, y, views)}
    test_ll = {v: nb[v].loglik(te.counts[v]) for v in views}
    truth = np.asarray(te.labels)
    out = {}
    for name, tau in taus.items():
        rng = np.random.default_rng([seed, split])
        lp0 = _log_softmax(log_prior + tau[b.first] * test_ll[b.first])
        right = {c: np.argmax(lp0 + tau[c] * test_ll[c], axis=1) == truth for c in cands}
        full = np.argmax(log_prior + sum(tau[v] * test_ll[v] for v in views), axis=1) == truth
        greedy = np.empty(len(truth), dtype=bool)
        chosen = []
        for j in range(len(truth)):
            ig = {c: info_gain(lp0[j], nb[c], tau[c], rng) for c in cands}
            g = max(cands, key=ig.get)
            chosen.append(g)
            greedy[j] = right[g][j]
        acc = np.stack([right[c] for c in cands], axis=1).astype(np.float64)
        out[name] = {"tau": tau, "first": np.argmax(lp0, axis=1) == truth, "greedy": greedy, "random": acc.mean(axis=1),
                     "views": acc, "oracle": acc.max(axis=1), "full": full,
                     "choice": {c: chosen.count(c) / len(chosen) for c in cands}, "cands": cands}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bench", default="wine,cancer,digits,mfeat")
    p.add_argument("--part", default="heldout", choices=["tune", "heldout"])
    p.add_argument("--splits", default="0,1,2,3,4,5")
    args = p.parse_args(argv)
    splits = [int(s) for s in args.splits.split(",")]
    t0 = time.perf_counter()
    print(f"part {args.part}, splits {splits}; label accuracy after the first view and one more (points: greedy - random, "
          "paired SE over (split, object))")
    print(f"{'benchmark':10s} {'variant':9s} {'first':>6s} {'greedy':>7s} {'random':>7s} {'best':>6s} {'oracle':>7s} "
          f"{'all':>6s} {'g - r':>12s}  greedy's choice; tau")
    for bench in args.bench.split(","):
        runs = [run_split(bench, args.part, s) for s in splits]
        for name in ("plain", "tempered"):
            rs = [r[name] for r in runs]
            cat = lambda k: np.concatenate([r[k] for r in rs]).astype(np.float64)  # noqa: E731
            diff = cat("greedy") - cat("random")
            se = diff.std(ddof=1) / np.sqrt(diff.size)
            best = max(np.mean(np.concatenate([r["views"][:, i] for r in rs])) for i in range(len(rs[0]["cands"])))
            choice = {c: round(float(np.mean([r["choice"][c] for r in rs])), 2) for c in rs[0]["cands"]}
            tau = {v: round(float(np.median([r["tau"][v] for r in rs])), 3) for v in rs[0]["tau"]}
            print(f"{bench:10s} {name:9s} {cat('first').mean():6.3f} {cat('greedy').mean():7.3f} {cat('random').mean():7.3f} "
                  f"{best:6.3f} {cat('oracle').mean():7.3f} {cat('full').mean():6.3f} "
                  f"{100 * diff.mean():+6.1f} ({100 * se:.1f})  {choice}; median tau {tau}", flush=True)
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
