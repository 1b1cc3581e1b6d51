"""Does the first action hang on the seed? Agreement of the first action across seeds, against R resamples pooled.

On the authors' Experiment 1 data (vision first, the paper's N^m), for each number R of resamples pooled
in every recognition (``Session(..., n_resamples=R)``, K/R samples per resample: the same cost), fit the
model with seeds 0..S-1 and ask each fitted model for the first action on every test object (the session's
seed = the model's). Prints, per R, the share of objects whose first action is the same for all S seeds,
and the mean share of (object, seed) pairs that agree with the object's majority choice.

Usage::

    PYTHONPATH=src python bench/bench_stability.py [--data DIR] [--seeds 5] [--samples 5000] [--resamples 1 4 8]
    PYTHONPATH=src python bench/bench_stability.py --fixed-model      # only the session's seed varies
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

from mhdp.data import PAPER_RESAMPLE, load_dataset
from mhdp.model import MHDP
from mhdp.session import Session

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "active-perception-mhdp"


def first_actions(train, test, seeds, n_samples, n_resamples, n_iter, fixed_model=False, paper=True, calibrate=False):
    kw = dict(resample=PAPER_RESAMPLE) if paper else {}
    models = [MHDP(n_iter=n_iter, random_state=0 if fixed_model else s, **kw).fit(train) for s in seeds]
    out = []
    for j in range(test.n_objects):
        v = test.observation(j, ["v"])
        out.append([Session(m, v, n_samples=n_samples, n_resamples=n_resamples, random_state=s, calibrate=calibrate).suggest().action
                    for m, s in zip(models, seeds)])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--resamples", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--defaults", action="store_true",
                    help="the library's defaults (deterministic balancing) instead of the paper's random resampling")
    ap.add_argument("--calibrate", action="store_true", help="calibrated IG (Session(calibrate=True))")
    ap.add_argument("--fixed-model", action="store_true",
                    help="one model (seed 0) for all: only the session's seed (test resample and chains) varies")
    args = ap.parse_args(argv)
    train = load_dataset(args.data)
    test = load_dataset(args.data, split="test")
    seeds = list(range(args.seeds))
    what = "session seeds on one model" if args.fixed_model else "seeds of model and session"
    what += ", the library's defaults" if args.defaults else ", the paper's N^m (random resampling)"
    what += ", calibrated IG" if args.calibrate else ""
    print(f"{test.n_objects} objects, vision first, {args.seeds} {what}, K = {args.samples}")
    print("R    all seeds agree   pairs with the majority   seconds")
    for r in args.resamples:
        t0 = time.perf_counter()
        acts = first_actions(train, test, seeds, args.samples, r, args.iterations, args.fixed_model, not args.defaults,
                             args.calibrate)
        unanimous = sum(len(set(a)) == 1 for a in acts) / len(acts)
        majority = sum(Counter(a).most_common(1)[0][1] for a in acts) / (len(acts) * len(seeds))
        print(f"{r:<4d} {unanimous:15.0%}   {majority:23.0%}   {time.perf_counter() - t0:7.1f}")


if __name__ == "__main__":
    main()
