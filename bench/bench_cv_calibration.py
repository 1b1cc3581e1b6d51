"""Prototype: the IG's virtual-observation size per view fitted by cross-fitting on the training objects.

The library's calibration (``RecognitionSettings(calibrate=True)``) sets the virtual observations' size N_eff^m from
the overdispersion of the training histograms, and cannot scale up views that vary *less* than multinomial noise
(quantile bins: mfeat, cancer), where the IG is under-predicted. Here, for each benchmark (its weak first view
known), the training objects are split in two folds; a model fitted on one fold (library defaults) recognises the
other fold's objects from the first view, then from the first view and view m, and the realised KL between the
two posteriors is matched by the mean IG predicted with N_eff^m scaled by s (grid 0.25-8, log-log interpolation):
s_m per view. The full model's active perception (``realdata.harness.active_perception``, K = 1,000) then runs
with the library's N_eff^m and with N_eff^m x s_m for the IG only (recognition unchanged).

Not in the library: the scale depends on the observed state (here the benchmark's first view), and the fits and
recognitions cost 3-330 s per benchmark. Results in bench/README.md ("Round 5").

Usage::

    PYTHONPATH=src:bench python bench/bench_cv_calibration.py cancer:tune digits:tune mfeat:tune authors:tune
"""
from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

import realdata.harness as H  # noqa: E402
from mhdp.active import ModelPerception, RecognitionSettings, kl_divergence  # noqa: E402
from mhdp.data import Dataset  # noqa: E402
from mhdp.model import MHDP  # noqa: E402
from realdata import BUILDERS  # noqa: E402
from realdata.candidates import CANDIDATES  # noqa: E402


class ScaledAP(ModelPerception):
    """ModelPerception whose IG (only) uses N_eff^m x ``scales[m]`` features per virtual observation."""

    scales: dict = {}

    def _gain_terms(self, *args, **kwargs):
        keep = self.features
        self.features = {m: max(1, int(round(v * self.scales.get(m, 1.0)))) for m, v in keep.items()}
        try:
            return super()._gain_terms(*args, **kwargs)
        finally:
            self.features = keep


SCALES = np.array([0.25, 0.5, 1.0, 2.0, 4.0, 8.0])
K = 1000

def subset(ds, idx):
    return Dataset(ds.modalities, {m: ds.counts[m][idx] for m in ds.modalities}, [ds.object_ids[i] for i in idx],
                   labels=None if ds.labels is None else np.asarray(ds.labels)[idx])

def fit_scales(train, first, n_iter=100, seed=0, folds=2):
    J = train.n_objects
    order = np.random.default_rng(seed).permutation(J)
    pred = {}; real = {}
    for f in range(folds):
        held = np.sort(order[f::folds]); rest = np.sort(np.setdiff1d(np.arange(J), held))
        mdl = MHDP(n_iter=n_iter, random_state=seed).fit(subset(train, rest))
        ap = ModelPerception(mdl, settings=RecognitionSettings(n_samples=K), random_state=seed)
        base = dict(ap.features)
        cands = [m for m in mdl.modalities_ if m != first]
        rng = np.random.default_rng(seed + 1)
        obs = [ap.prepare(train.observation(int(j)), rng) for j in held]
        r0 = ap.recognize_many([{first: o[first]} for o in obs], random_state=rng, prepared=True)
        for m in cands:
            r1 = ap.recognize_many([{first: o[first], m: o[m]} for o in obs], random_state=rng, prepared=True)
            real.setdefault(m, []).extend(kl_divergence(b.posterior, a.posterior) for a, b in zip(r0, r1))
            for s in SCALES:
                ap.features = dict(base); ap.features[m] = max(1, int(round(base[m] * s)))
                pred.setdefault((m, s), []).extend(ap.set_gain(a, [m], random_state=rng).value for a in r0)
            ap.features = dict(base)
    out = {}
    for m in real:
        target = np.mean(real[m])
        p = np.array([np.mean(pred[(m, s)]) for s in SCALES])
        # log-log interpolation of mean predicted IG vs scale; clip to the grid
        if target <= p[0]: s = SCALES[0]
        elif target >= p[-1]: s = SCALES[-1]
        else:
            i = np.searchsorted(p, target); i = min(max(i, 1), len(p) - 1)
            t = (np.log(target) - np.log(p[i - 1])) / (np.log(p[i]) - np.log(p[i - 1]))
            s = float(np.exp(np.log(SCALES[i - 1]) + t * (np.log(SCALES[i]) - np.log(SCALES[i - 1]))))
        out[m] = (s, float(target), p.round(3).tolist())
    return out

def run(name, part, n_objects=100):
    B = BUILDERS[name](part)
    t0 = time.time()
    sc = fit_scales(B.train, B.first)
    print(f"=== {name} {part}: scales fitted in {time.time()-t0:.0f}s", flush=True)
    for m, (s, tgt, p) in sc.items():
        print(f"   {m}: scale {s:.2f}  realised {tgt:.3f}  predicted by scale {p}")
    f = H.fit_candidate(CANDIDATES["defaults"], B.train, 100, 0, authors=(name == "authors"))
    for tag, scales in (("library", {}), ("cv", {m: v[0] for m, v in sc.items()})):
        ScaledAP.scales = scales
        H.ModelPerception = ScaledAP  # the harness builds its ModelPerception from this name
        try:
            r = H.active_perception(f, B.train.labels, B.test, B.first, n_objects, K, 0)
        finally:
            H.ModelPerception = ModelPerception
        ratios = {m: round(v["ratio"], 2) for m, v in r["calibration"].items()}
        print(f"   {tag:8s} acc g/r {r['g_acc1']:.3f}/{r['r_acc1']:.3f} ({100*(r['g_acc1']-r['r_acc1']):+.1f}, se {100*r['se_diff_acc1']:.1f})"
              f" lacc g/r {r['g_lacc1']:.3f}/{r['r_lacc1']:.3f} KL g/r {r['g_kl1']:.3f}/{r['r_kl1']:.3f} ({100*(r['g_kl1']/r['r_kl1']-1):+.0f}%)"
              f" choice {({k: round(v, 2) for k, v in r['greedy_choice'].items()})} ratios {ratios}", flush=True)


if __name__ == "__main__":
    for arg in sys.argv[1:] or ["cancer:tune"]:
        bench, _, part = arg.partition(":")
        run(bench, part or "tune")
