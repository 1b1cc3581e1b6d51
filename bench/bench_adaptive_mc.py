"""Adaptive Monte Carlo against fixed K = 5,000: same decisions, at what fraction of the time?

Run ``python bench/bench_adaptive_mc.py [--exp2-objects N] [--target-se SE] [--json OUT]``.

For Experiment 1 (the authors' data, if present at ``../shared/data/active-perception-mhdp``;
vision first, all 17 test objects) and Experiment 2 (the synthetic recipe, modality 1 first, a
subset of the 63 objects), every decision that greedy takes with fixed K = 5,000 is replayed from
the same posterior samples (:func:`mhdp.diagnostics.compare_adaptive_mc`; a single decision of lazy
greedy from fresh values is the same as greedy's, so greedy stands for both):

* with adaptive Monte Carlo (``AdaptiveMC(target_se)``: 500 samples first, doubled until the
  standard error reaches the target or the comparison the evaluation feeds is settled);
* with fixed K but another stream of virtual observations, and with fixed K on a new recognition
  chain — how often fixed K agrees with itself, the yardstick for the share above.

It prints the share of decisions that agree with the fixed-K choice, the regret of each choice
against an independent K = 5,000 scoring of every candidate (where candidates nearly tie, as in
Experiment 2, the choice itself is a coin toss even for K = 5,000), and the ratio of IG evaluation
time (adaptive / fixed), all measured in the same run; recognition time is the same for both
(the samples are shared) and printed separately.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

try:
    import mhdp  # noqa: F401
except ImportError:  # running from a source checkout
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from mhdp.active import RecognitionSettings
from mhdp.decision import AdaptiveMC
from mhdp.diagnostics import compare_adaptive_mc
from mhdp.datasets import synthetic
from mhdp.data import PAPER_RESAMPLE, load_dataset
from mhdp.model import MHDP
from mhdp.representation import Representation

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "active-perception-mhdp"


def report(name, r):
    for m in ("greedy",):
        e = r[m]
        print(f"{name:5s} {m:6s}  decisions {e['decisions']:4d}  same as K=5000: {100 * e['share_same_as_fixed']:5.1f}%  "
              f"(K=5000 rerun: {100 * e['share_fixed_rerun_same']:5.1f}%, new chain: {100 * e['share_fixed_new_chain_same']:5.1f}%)  "
              f"IG time {e['ig_seconds_adaptive']:6.2f} s vs {e['ig_seconds_fixed']:6.2f} s = {e['time_ratio']:.2f}x  "
              f"mean samples/evaluation {e['mean_samples_per_evaluation']:.0f}")
        print(f"{'':13s}regret vs an independent K=5000 scoring: fixed {e['regret_fixed']:.4f}, adaptive {e['regret_adaptive']:.4f} nats; "
              f"adaptive choice within 2 SE of the best: {100 * e['share_adaptive_within_2se_of_best']:.1f}%")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--exp2-objects", type=int, default=10, help="how many of the 63 synthetic objects (spread over the classes)")
    ap.add_argument("--target-se", type=float, default=0.02)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    mc = AdaptiveMC(target_se=args.target_se)
    out = {"target_se": args.target_se}
    if (args.data / "training").is_dir():
        tr = load_dataset(args.data)
        te = load_dataset(args.data, split="test")
        model = MHDP(random_state=0, representation=Representation(resample=PAPER_RESAMPLE)).fit(tr)
        out["exp1"] = compare_adaptive_mc(model, te, ["v"], methods=("greedy",), mc=mc, settings=RecognitionSettings(n_samples=5000), random_state=0)
        report("exp1", out["exp1"])
    else:
        print(f"(no Experiment 1 data at {args.data}: skipped)")
    ds = synthetic(random_state=0)
    model = MHDP(random_state=0).fit(ds)
    step = max(1, 63 // args.exp2_objects)
    objs = list(range(0, 63, step))[: args.exp2_objects]
    out["exp2"] = compare_adaptive_mc(model, ds, ["m1"], methods=("greedy",), mc=mc, settings=RecognitionSettings(n_samples=5000), objects=objs, random_state=0)
    report("exp2", out["exp2"])
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
