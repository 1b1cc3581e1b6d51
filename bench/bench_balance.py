"""What the default balance rule costs: MHDP() (balance "adaptive") against representation="dispersion", in the same run.

    PYTHONPATH=src:bench python bench/bench_balance.py [--repeats 5] [--n-iter 100]

On data of comparable modality sizes "adaptive" runs a "worth-median" pilot fit (a quarter of the sweeps).
When the pilot scales nothing (multinomial histograms: the Experiment 2 recipe, 630 objects) the fit goes on from
the pilot's sweeps, so it should cost what the "dispersion" fit costs; when it scales (aeon's JapaneseVowels, the
``vowels`` benchmark, if aeon's data files are installed) the fit runs on fewer features after the pilot. Medians of
``--repeats`` fits, each rule in turn, after a warm-up that compiles the kernels; the ratio is adaptive / dispersion.
"""
import argparse
import time

import numpy as np

from mhdp import MHDP
from mhdp.datasets import synthetic
from mhdp.representation import Representation


def _time(ds, balance, n_iter, repeats):
    out, model = [], None
    for r in range(repeats):
        t0 = time.perf_counter()
        model = MHDP(n_iter=n_iter, random_state=r, representation=Representation(balance=balance)).fit(ds)
        out.append(time.perf_counter() - t0)
    return float(np.median(out)), model


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--n-iter", type=int, default=100)
    a = p.parse_args(argv)
    MHDP(n_iter=25, random_state=0).fit(synthetic(n_objects=21, random_state=0))  # compile the kernels
    cases = [("Experiment 2 recipe, 630 objects", synthetic(n_objects=630, random_state=0))]
    try:
        from realdata import BUILDERS

        cases.append(("vowels (270 training objects)", BUILDERS["vowels"]().train))
    except ImportError as e:
        print(f"(vowels skipped: {e})")
    print(f"{'data':<36}{'dispersion s':>14}{'adaptive s':>12}{'ratio':>8}  scaled by adaptive")
    for name, ds in cases:
        t_d, _ = _time(ds, "dispersion", a.n_iter, a.repeats)
        t_a, m = _time(ds, "adaptive", a.n_iter, a.repeats)
        scaled = {k: v for k, v in m.balance_.items() if v is not None}
        print(f"{name:<36}{t_d:14.2f}{t_a:12.2f}{t_a / t_d:8.2f}  {scaled or 'nothing'}", flush=True)


if __name__ == "__main__":
    main()
