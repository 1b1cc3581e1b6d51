"""Labelled real-data benchmarks for issue 8 (see bench/README.md, "bench_realdata.py").

    PYTHONPATH=src:bench python bench/bench_realdata.py [--quick] [--part tune|heldout]
        [--bench digits,mfeat,authors] [--candidates defaults,paper,...] [--no-ap] [--json OUT]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

from mhdp.data import Dataset  # noqa: E402
from mhdp.labels import label_evidence  # noqa: E402
from realdata import BUILDERS  # noqa: E402
from realdata.candidates import CANDIDATES  # noqa: E402

OFFICIAL = ("authors", "motions", "vowels", "appliances")  # benchmarks with one fixed train / test split
from realdata.harness import (active_perception, category_scores, first_action_agreement, fit_candidate,  # noqa: E402
                              reference_clusterings, target_counts, tomotopy_scores)


def drop_views(bench, views):
    """The benchmark without the modalities ``views`` (those it has); its first view must stay."""
    gone = [v for v in views if v in bench.train.modalities]
    if not gone:
        return bench
    if bench.first in gone:
        raise SystemExit(f"--drop-views: {bench.first!r} is {bench.name}'s first view")

    def without(ds):
        keep = tuple(m for m in ds.modalities if m not in gone)
        return Dataset(keep, {m: ds.counts[m] for m in keep}, list(ds.object_ids), labels=ds.labels)

    return dataclasses.replace(bench, train=without(bench.train), test=without(bench.test),
                               note=f"{bench.note}; without {','.join(gone)}")


def print_ap(cn, first, K, r):
    """The active-perception lines of one candidate and first view."""
    print(f"-- active perception, {cn}: {r['n']} test objects, first = {first}, K = {K} ({r['seconds']:.0f} s)")
    print(f"   accuracy  first only {r['acc0']:.3f}  full {r['acc_full']:.3f}   label accuracy first only "
          f"{r['lacc0']:.3f}  full {r['lacc_full']:.3f}")
    for step in (1, 2):
        print(f"   after {step}: acc greedy {r[f'g_acc{step}']:.3f} random {r[f'r_acc{step}']:.3f} "
              f"oracle {r[f'o_acc{step}']:.3f} | label acc greedy {r[f'g_lacc{step}']:.3f} random "
              f"{r[f'r_lacc{step}']:.3f} oracle {r[f'o_lacc{step}']:.3f} | KL greedy {r[f'g_kl{step}']:.3f} "
              f"random {r[f'r_kl{step}']:.3f} oracle {r[f'o_kl{step}']:.3f}")
    print(f"   after 1, greedy - random (paired SE): acc {r['g_acc1'] - r['r_acc1']:+.3f} ({r['se_diff_acc1']:.3f}) "
          f"label acc {r['g_lacc1'] - r['r_lacc1']:+.3f} ({r['se_diff_lacc1']:.3f}) KL "
          f"{r['g_kl1'] - r['r_kl1']:+.3f} ({r['se_diff_kl1']:.3f}); best single view: acc {r['b_acc1']:.3f} "
          f"label acc {r['b_lacc1']:.3f}")
    print("   greedy first choice: " + ", ".join(f"{m} {v:.2f}" for m, v in r["greedy_choice"].items()))
    print("   calibration (one view after the first): modality pred IG / realised KL / ratio / realised label KL "
          "/ ratio to the target's KL | top prob / acc / label acc")
    for m, v in r["calibration"].items():
        print(f"     {m:<6} {v['pred']:.3f} / {v['real']:.3f} / {v['ratio']:.2f} / {v['real_label']:.3f} / "
              f"{v['ratio_target']:.2f} | {v['top']:.3f} / {v['acc']:.3f} / {v['lacc']:.3f}")
    sys.stdout.flush()

def print_first_mean(cn, per_first):
    """Greedy - random after one action, averaged over the first views (each view's objects weigh the same)."""
    keys = ("g_acc1", "r_acc1", "o_acc1", "g_lacc1", "r_lacc1", "o_lacc1", "g_kl1", "r_kl1")
    m = {k: float(np.mean([r[k] for r in per_first.values()])) for k in keys}
    print(f"-- {cn}, mean over the {len(per_first)} first views, after 1: acc greedy {m['g_acc1']:.3f} random "
          f"{m['r_acc1']:.3f} oracle {m['o_acc1']:.3f} | label acc greedy {m['g_lacc1']:.3f} random {m['r_lacc1']:.3f} "
          f"oracle {m['o_lacc1']:.3f} | KL greedy {m['g_kl1']:.3f} random {m['r_kl1']:.3f} "
          f"({100 * (m['g_kl1'] / m['r_kl1'] - 1):+.0f}%)", flush=True)
    se = {k: [r[f"se_diff_{k}1"] for r in per_first.values()] for k in ("acc", "lacc", "kl")}
    print(f"   greedy - random: acc {m['g_acc1'] - m['r_acc1']:+.3f}, label acc {m['g_lacc1'] - m['r_lacc1']:+.3f}; "
          "paired SE per first view " + ", ".join(f"{k} {min(v):.3f}-{max(v):.3f}" for k, v in se.items()), flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer sweeps, samples and test objects")
    p.add_argument("--part", default="tune", choices=["tune", "heldout"])
    p.add_argument("--bench", default="digits,mfeat,authors")
    p.add_argument("--candidates", default="defaults,paper,eq100-ml-g5-3ch")
    p.add_argument("--ap", default="defaults,paper,eq100-ml-g5-3ch", help="candidates to run active perception on ('' = none)")
    p.add_argument("--no-ap", action="store_true")
    p.add_argument("--no-tomotopy", action="store_true")
    p.add_argument("--agreement", default="defaults,paper,eq100-ml-g5-3ch", help="candidates for the 5-seed first-action agreement")
    p.add_argument("--n-iter", type=int, default=None)
    p.add_argument("--samples", type=int, default=None, help="K for recognition / IG (default 1000, quick 300)")
    p.add_argument("--ap-objects", type=int, default=None, help="test objects in the active-perception loop")
    p.add_argument("--n-test", type=int, default=None,
                   help="test objects per class (digits, mfeat; default 10; at most 70 for digits, 80 for mfeat)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fit-seeds", default=None,
                   help="e.g. 0,1,2: only the category table, mean (min) ARI / NMI over these fit seeds")
    p.add_argument("--preference", action="store_true",
                   help="per view: log marginal likelihood of the labels' partition minus the fitted one's")
    p.add_argument("--drop-views", default="", metavar="V1,V2",
                   help="leave these modalities out of every benchmark that has them (e.g. fac: which view decides?)")
    p.add_argument("--first", default="", metavar="VIEW|all",
                   help="the view seen first in the active-perception loop (default: the benchmark's; 'all': each "
                        "view in turn, and the mean over them)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    n_iter = a.n_iter or (30 if a.quick else 100)
    K = a.samples or (300 if a.quick else 1000)
    n_ap = a.ap_objects or (10 if a.quick else 20)
    cands = [c for c in a.candidates.split(",") if c]
    ap_c = [] if a.no_ap else [c for c in a.ap.split(",") if c]
    ag_c = [c for c in a.agreement.split(",") if c]
    results = {"n_iter": n_iter, "K": K, "part": a.part, "bench": {}}
    t_all = time.perf_counter()
    for bname in a.bench.split(","):
        B = BUILDERS[bname](a.part, n_test=a.n_test) if a.n_test and bname not in OFFICIAL else BUILDERS[bname](a.part)
        B = drop_views(B, [v for v in a.drop_views.split(",") if v])
        res = results["bench"][bname] = {"fits": {}, "ap": {}}
        means = {m: round(float(B.train.counts[m].sum(1).mean()), 1) for m in B.train.modalities}
        print(f"\n=== {bname} (part {B.part}): {B.train.n_objects} train / {B.test.n_objects} test objects, "
              f"{len(np.unique(B.train.labels))} labels; mean features per object {means}; {B.note}", flush=True)
        print(f"{'candidate':<18}{'ARI':>7}{'NMI':>7}{'C':>5}{'fit s':>8}  chains-ARI  alpha0 / N^m")
        fitted = {}
        if a.fit_seeds:
            seeds = [int(x) for x in a.fit_seeds.split(",")]
            for cn in cands:
                rows = []
                for sd in seeds:
                    f = fit_candidate(CANDIDATES[cn], B.train, n_iter, sd, authors=(bname == "authors"))
                    sc = category_scores(f.model, B.train.labels)
                    rows.append((sc["ari"], sc["nmi"], sc["C"], f.seconds, np.nan if f.chain_ari is None else f.chain_ari))
                r = np.array(rows)
                res["fits"][cn] = {"ari": r[:, 0].tolist(), "nmi": r[:, 1].tolist(), "C": r[:, 2].tolist(),
                                   "seconds": r[:, 3].tolist(), "chain_ari": r[:, 4].tolist()}
                ca = "" if np.all(np.isnan(r[:, 4])) else f"{np.nanmean(r[:, 4]):.3f}"
                print(f"{cn:<18}{r[:, 0].mean():7.3f}{r[:, 1].mean():7.3f}{r[:, 2].mean():5.1f}{r[:, 3].mean():8.1f}  "
                      f"{ca:>10}  (mean of seeds {seeds}; min ARI {r[:, 0].min():.3f})", flush=True)
            continue
        for cn in cands:
            c = CANDIDATES[cn]
            f = fit_candidate(c, B.train, n_iter, a.seed, authors=(bname == "authors"))
            fitted[cn] = f
            sc = category_scores(f.model, B.train.labels)
            sc.update(seconds=f.seconds, chain_ari=f.chain_ari, alpha0=f.alpha0)
            res["fits"][cn] = sc
            extra = "" if f.alpha0 is None else " a0=" + ",".join(f"{m}:{v:.2g}" for m, v in f.alpha0.items())
            temper = getattr(f.model, "temper_", None) or {}
            if any(t != 1.0 for t in temper.values()):
                sc["temper"] = dict(temper)
                extra += " temper=" + ",".join(f"{m}:{t:.2g}" for m, t in temper.items())
            nm = {m: v for m, v in (f.model.resample_ or {}).items() if v}
            if c.balance in ("det", "weight"):
                nm = {m: v for m, v in target_counts(B.train, c.rule).items() if v}
            ca = "" if f.chain_ari is None else f"{f.chain_ari:.3f}"
            print(f"{cn:<18}{sc['ari']:7.3f}{sc['nmi']:7.3f}{sc['C']:5d}{f.seconds:8.1f}  {ca:>10}  {nm}{extra}",
                  flush=True)
            if a.preference:
                pref = label_evidence(f.model)
                res["fits"][cn]["preference"] = pref
                print(f"{'':<18}labels' partition - fitted, log ML per view (nats): "
                      + ", ".join(f"{m} {v:+.0f}" for m, v in pref.items()) + f"; sum {sum(pref.values()):+.0f}")
        for tag, sc in reference_clusterings(B.train).items():  # told the number of classes: a reference, no peer
            res["fits"][tag] = sc
            print(f"{tag:<18}{sc['ari']:7.3f}{sc['nmi']:7.3f}{sc['C']:5d}{sc['seconds']:8.1f}  (mean of 3 seeds; "
                  "standardised sqrt proportions)", flush=True)
        if not a.no_tomotopy:
            # grid on the balanced input (cheap); the raw input (up to ~10^7 tokens) with the grid's best setting
            bal = target_counts(B.train, "eq100")
            best = None
            for k0 in ((20,) if a.quick else (10, 20, 40)):
                for alpha in ((0.1,) if a.quick else (0.1, 1.0)):
                    s = tomotopy_scores(B.train, a.seed, bal, initial_k=k0, alpha=alpha, iters=200 if a.quick else 500)
                    s["settings"] = dict(initial_k=k0, alpha=alpha)
                    if best is None or s["ari"] > best["ari"]:
                        best = s
            raw = tomotopy_scores(B.train, a.seed, None, iters=100 if a.quick else 200, **best["settings"])
            raw["settings"] = best["settings"]
            for tag, s in (("tomotopy raw", raw), ("tomotopy eq100", best)):
                res["fits"][tag] = s
                print(f"{tag:<18}{s['ari']:7.3f}{s['nmi']:7.3f}{s['C']:5d}{s['seconds']:8.1f}  "
                      f"{s['settings']} (eta 0.01, gamma 1; grid best on eq100)", flush=True)
        firsts = list(B.train.modalities) if a.first == "all" else [a.first or B.first]
        for cn in ap_c:
            if cn not in fitted:
                continue
            per_first = {}
            for first in firsts:
                t0 = time.perf_counter()
                r = active_perception(fitted[cn], B.train.labels, B.test, first, n_ap, K, a.seed)
                r["seconds"] = time.perf_counter() - t0
                per_first[first] = r
                print_ap(cn, first, K, r)
            res["ap"][cn] = per_first[firsts[0]] if len(firsts) == 1 else per_first
            if len(firsts) > 1:
                print_first_mean(cn, per_first)
        if bname == "authors":
            res["agreement"] = {}
            for cn in ag_c:
                ag = first_action_agreement(CANDIDATES[cn], B, list(range(5)), n_iter, K)
                ag1 = first_action_agreement(CANDIDATES[cn], B, list(range(5)), n_iter, K, fixed_fit=True)
                res["agreement"][cn] = {"fit_and_decision": ag, "decision_only": ag1}
                print(f"-- first-action agreement (vision first, 5 seeds), {cn}: seeds of fit + decision: "
                      f"all 5 same {ag['all_same']:.3f}, pairwise {ag['pairwise']:.3f}; model fixed, seeds of the "
                      f"decision only: all 5 same {ag1['all_same']:.3f}, pairwise {ag1['pairwise']:.3f}", flush=True)
    print(f"\ntotal {time.perf_counter() - t_all:.0f} s")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(results, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
