"""Does the first action hang on the seed? Agreement of the first action across seeds, against R resamples pooled.

On the authors' Experiment 1 data (vision first, the paper's N^m), for each number R of resamples pooled
in every recognition (``Session(..., settings=RecognitionSettings(n_resamples=R))``, K/R samples per resample: the same cost), fit the
model with seeds 0..S-1 and ask each fitted model for the first action on every test object (the session's
seed = the model's). Prints, per R, the share of objects whose first action is the same for all S seeds,
and the mean share of (object, seed) pairs that agree with the object's majority choice.

Usage::

    PYTHONPATH=src python bench/bench_stability.py [--data DIR] [--seeds 5] [--samples 5000] [--resamples 1 4 8]
    PYTHONPATH=src python bench/bench_stability.py --fixed-model      # only the session's seed varies
    PYTHONPATH=src python bench/bench_stability.py --defaults --calibrate --fixed-model --resamples 1 --max-draws 1
                                                                       # one recognition per decision (before)
    PYTHONPATH=src python bench/bench_stability.py --defaults --calibrate --resamples 1 --ensemble 1 2 4
                                                                       # decisions averaged over C fitted models
    PYTHONPATH=src python bench/bench_stability.py --bench motions --calibrate --resamples 1 --ensemble 1 4 \
        --indifference 0.05 --samples 1000                             # another benchmark (its held-out part)

With ``--ensemble C [C ...]`` seed s fits the models of :func:`mhdp.ensemble.fit_ensemble` ``(train, max C,
random_state=s)`` (the first is the model of seed s, the others seeded from [s, 43, c]; the C models of a
smaller ensemble are the first C of a larger one) and each decision is ``Session(models[:C], ...)``: the action
maximising the information gain averaged over the C models. The last column is the median decision time
relative to C = 1 in the same run. ``--regret M`` adds the mean (and largest) regret of the choices: the gain
lost against the best action under a reference, the gain averaged over M further fits (seeds of their own).

Decisions use the library's default adaptive budget (:data:`mhdp.decision.DECISION_MC`: up to 16
recognitions for near-ties, then the tie rule) unless ``--max-draws 1`` (one recognition, the highest
estimate wins) or other ``--max-draws`` / ``--z`` / ``--z-stop`` / ``--no-tie-rule`` are given. Besides agreement it
prints the median and mean seconds per decision (the first ``suggest()``, recognition included), the share of
decisions that drew more than one recognition and the share where the tie rule chose.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter
from pathlib import Path

from mhdp.active import RecognitionSettings
from mhdp.decision import DECISION_MC, AdaptiveMC
from mhdp.data import PAPER_RESAMPLE, load_dataset
from mhdp.ensemble import fit_ensemble
from mhdp.representation import Representation
from mhdp.session import Session

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "active-perception-mhdp"


def first_actions(train, test, seeds, n_samples, n_resamples, n_iter, fixed_model=False, paper=True, calibrate=False,
                  mc=DECISION_MC, stats=None, ensemble=(1,), first="v"):
    """The first action chosen for every test object by every seed, per ensemble size: ``{C: [[action per seed]
    per object]}``; ``stats`` (a dict) collects, per C, timings and ties."""
    kw = dict(representation=Representation(resample=PAPER_RESAMPLE)) if paper else {}
    sizes = list(ensemble)
    most = max(sizes)
    if fixed_model:  # one fit (the same for every seed)
        models = [fit_ensemble(train, most, random_state=0, n_iter=n_iter, **kw)] * len(seeds)
    else:
        models = [fit_ensemble(train, most, random_state=s, n_iter=n_iter, **kw) for s in seeds]
    stats = {} if stats is None else stats
    for c in sizes:
        stats[c] = dict(seconds=[], refined=0, tied=0, decisions=0)
    out = {c: [] for c in sizes}
    for j in range(test.n_objects):
        v = test.observation(j, [first])
        rows = {c: [] for c in sizes}
        for ms, s in zip(models, seeds):
            for c in sizes:
                st = stats[c]
                t0 = time.perf_counter()
                sess = Session(ms[0] if c == 1 else ms[:c], v, settings=RecognitionSettings(n_samples=n_samples, n_resamples=n_resamples, calibrate=calibrate),
                               random_state=s, mc=mc)
                sug = sess.suggest()
                st["seconds"].append(time.perf_counter() - t0)
                st["refined"] += any(e.n_samples > c * n_samples for e in sug.gains.values())  # more than one recognition
                st["tied"] += bool(sug.tied)
                st["decisions"] += 1
                rows[c].append(sug.action)
        for c in sizes:
            out[c].append(rows[c])
    return out


def reference_gains(train, test, n_models, n_samples, n_iter, paper=True, calibrate=False, first="v"):
    """Per test object, action -> the information gain averaged over ``n_models`` further fits (mc=None each).

    Their seeds (:func:`mhdp.ensemble.ensemble_seeds` of 1,000,003) are not those of the decisions' models: the
    reference is the posterior-mean gain of a Bayesian average over training states, measured out of sample.
    """
    kw = dict(representation=Representation(resample=PAPER_RESAMPLE)) if paper else {}
    models = fit_ensemble(train, n_models, random_state=1_000_003, n_iter=n_iter, **kw)
    out = []
    for j in range(test.n_objects):
        v = test.observation(j, [first])
        per = [Session(m, v, settings=RecognitionSettings(n_samples=n_samples, calibrate=calibrate), random_state=m.random_state, mc=None).suggest()
               for m in models]
        out.append({a: statistics.fmean(p.gains[a].value for p in per) for a in per[0].gains})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--bench", default=None, help="a labelled benchmark of bench/realdata (e.g. motions) instead of the "
                    "authors' data: its train / test split, the library's defaults (implies --defaults)")
    ap.add_argument("--first", default=None, help="the view seen first (default: v, or the benchmark's)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--resamples", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--defaults", action="store_true",
                    help="the library's defaults (deterministic balancing) instead of the paper's random resampling")
    ap.add_argument("--calibrate", action="store_true", help="calibrated IG (Session(calibrate=True))")
    ap.add_argument("--fixed-model", action="store_true",
                    help="one model (seed 0) for all: only the session's seed (test resample and chains) varies")
    ap.add_argument("--max-draws", type=int, default=DECISION_MC.max_draws,
                    help="most recognitions a near-tie decision draws (1: one recognition, the highest estimate; "
                         f"default {DECISION_MC.max_draws})")
    ap.add_argument("--z", type=float, default=DECISION_MC.z, help="standard errors that separate two actions")
    ap.add_argument("--z-stop", type=float, default=DECISION_MC.z_stop,
                    help="standard errors a lead needs before the cap to stop drawing")
    ap.add_argument("--no-tie-rule", action="store_true",
                    help="at the cap the highest estimate wins (no cheapest-then-first rule)")
    ap.add_argument("--indifference", type=float, default=DECISION_MC.indifference,
                    help="gains closer to the best than this share of it are a tie for the tie rule "
                         f"(AdaptiveMC(indifference=...); default {DECISION_MC.indifference:g})")
    ap.add_argument("--ensemble", type=int, nargs="+", default=[1], metavar="C",
                    help="decide by the IG averaged over C models fitted with seeds derived from the seed "
                         "(several values: each, on the same fits; default 1)")
    ap.add_argument("--regret", type=int, default=0, metavar="M",
                    help="also the mean regret of the choices: the reference gain (averaged over M further fits) of "
                         "the reference's best action minus that of the chosen one")
    args = ap.parse_args(argv)
    mc = AdaptiveMC(k_min=None, z=args.z, max_draws=args.max_draws, break_ties=not args.no_tie_rule, z_stop=args.z_stop,
                    indifference=args.indifference)
    if args.bench:
        import sys

        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from realdata import BUILDERS

        b = BUILDERS[args.bench]("heldout")
        train, test, first, args.defaults = b.train, b.test, args.first or b.first, True
    else:
        train, test, first = load_dataset(args.data), load_dataset(args.data, split="test"), args.first or "v"
    seeds = list(range(args.seeds))
    what = "session seeds on one model" if args.fixed_model else "seeds of model and session"
    what += ", the library's defaults" if args.defaults else ", the paper's N^m (random resampling)"
    what += ", calibrated IG" if args.calibrate else ""
    what += (f", up to {args.max_draws} recognitions per decision (z = {args.z:g}, z_stop = {args.z_stop:g}, "
             f"indifference = {args.indifference:g}")
    what += ", no tie rule)" if args.no_tie_rule else ", tie rule)"
    print(f"{test.n_objects} objects, {first} first, {args.seeds} {what}, K = {args.samples}")
    ref = None
    if args.regret:
        ref = reference_gains(train, test, args.regret, args.samples, args.iterations, not args.defaults, args.calibrate,
                              first)
    print("R    C    all seeds agree   pairs with the majority   s/decision (median, mean)   refined   tie rule"
          "   seconds   time vs C=1" + ("   regret (mean, max nats)" if ref else ""))
    for r in args.resamples:
        t0 = time.perf_counter()
        st = {}
        acts = first_actions(train, test, seeds, args.samples, r, args.iterations, args.fixed_model, not args.defaults,
                             args.calibrate, mc=mc, stats=st, ensemble=args.ensemble, first=first)
        elapsed = time.perf_counter() - t0
        base = statistics.median(st[min(args.ensemble)]["seconds"])
        for c in args.ensemble:
            a_c, s_c = acts[c], st[c]
            unanimous = sum(len(set(a)) == 1 for a in a_c) / len(a_c)
            majority = sum(Counter(a).most_common(1)[0][1] for a in a_c) / (len(a_c) * len(seeds))
            n = s_c["decisions"]
            sec = s_c["seconds"]
            print(f"{r:<4d} {c:<4d} {unanimous:15.0%}   {majority:23.0%}   {statistics.median(sec):15.3f}, "
                  f"{statistics.mean(sec):5.3f}   {s_c['refined'] / n:7.0%}   {s_c['tied'] / n:8.0%}   {elapsed:7.1f}"
                  f"   {statistics.median(sec) / base:11.2f}" + (_regret(ref, a_c) if ref else ""))


def _regret(ref, acts):
    """Mean and max over (object, seed) of the reference gain of the reference's best action minus the chosen one's."""
    reg = [max(g.values()) - g[a] for g, row in zip(ref, acts) for a in row]
    return f"   {statistics.fmean(reg):8.4f}, {max(reg):.3f}"


if __name__ == "__main__":
    main()
