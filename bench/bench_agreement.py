"""Does the first action hang on the fit's seed? (issue 8, rounds 7 and 8)

Held-out part of each benchmark (the official test set for motions / vowels; at most 60 test objects, a fixed
stride), the benchmark's first view: the greedy first action of each test object for fit-and-decision seeds 0-4
(``realdata.harness.first_action_agreement``), per candidate (default: the library's defaults and
``temper="labels"``). Prints the share of objects whose 5 choices agree and the mean pairwise agreement.

    PYTHONPATH=src:bench python bench/bench_agreement.py cancer,wine,digits            # ~25 s (round 7)
    PYTHONPATH=src:bench python bench/bench_agreement.py motions,vowels defaults,disp-sm  # round 8
"""
import dataclasses
import sys

import numpy as np

from realdata import BUILDERS
from realdata.candidates import CANDIDATES
from realdata.harness import first_action_agreement


def main(argv=None):
    args = list(argv or sys.argv[1:])
    names = (args[0] if args else "cancer,wine,digits").split(",")
    cands = (args[1] if len(args) > 1 else "defaults,defaults-temper").split(",")
    for bname in names:
        b = BUILDERS[bname](part="heldout")
        if b.test.n_objects > 60:
            idx = np.linspace(0, b.test.n_objects - 1, 60).round().astype(int)
            b = dataclasses.replace(b, test=b.test.subset(idx))
        for c in cands:
            ag = first_action_agreement(CANDIDATES[c], b, list(range(5)), 100, 1000)
            print(f"{bname:8s} {c:16s} all 5 seeds agree {ag['all_same']:.2f}, pairs {ag['pairwise']:.2f}", flush=True)


if __name__ == "__main__":
    main()
