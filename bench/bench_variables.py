"""What one categorical per variable costs (Representation(variables="auto") against variables=None), in the same run.

On the mfeat benchmark (tune part: 200 training objects; four quantile-binned views of 6-76 variables
beside two histograms), medians of ``--repeats`` runs of:

- a fit (``--n-iter`` sweeps, the library's defaults otherwise);
- one information-gain evaluation of each quantile view from a recognition of ``mor`` (K = ``--samples``):
  with variables the view is V parts of 4 bins (one feature each), without it one part of 4 V bins
  (V features);
- one recognition from all views.

    PYTHONPATH=src:bench python bench/bench_variables.py [--repeats 5] [--n-iter 50] [--samples 1000]
"""
from __future__ import annotations

import argparse

import numpy as np

from bench_infogain import _median_ms
from mhdp.active import ModelPerception, RecognitionSettings
from mhdp.model import MHDP
from mhdp.representation import Representation
from realdata import builders


def median_time(f, repeats):
    """Median seconds of ``repeats`` calls (bench_infogain's timer)."""
    return _median_ms(f, repeats) / 1e3


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--n-iter", type=int, default=50)
    p.add_argument("--samples", type=int, default=1000)
    a = p.parse_args(argv)
    b = builders.mfeat("tune")
    obs = b.test.observation(0)
    rows = {}
    for v in ("auto", None):
        model = MHDP(n_iter=a.n_iter, random_state=0, representation=Representation(variables=v)).fit(b.train)  # warm the kernels
        fit = median_time(lambda: MHDP(n_iter=a.n_iter, random_state=0, representation=Representation(variables=v)).fit(b.train), a.repeats)
        ap = ModelPerception(model, settings=RecognitionSettings(n_samples=a.samples), random_state=0)
        r0 = ap.recognize({"mor": obs["mor"]}, random_state=0)
        ig = {m: median_time(lambda m=m: ap.set_gain(r0, [m], random_state=1), a.repeats) for m in ("fou", "kar", "zer")}
        rec = median_time(lambda: model.recognize(obs, a.samples, random_state=0), a.repeats)
        rows[v] = (fit, ig, rec, model.variables_)
    (fa, iga, ra, va), (fn, ign, rn, _) = rows["auto"], rows[None]
    print(f"mfeat tune, 200 training objects; variables found: "
          f"{ {m: x for m, x in va.items() if x} }; medians of {a.repeats}")
    print(f"{'what':<34} {'variables':>10} {'None':>10} {'ratio':>7}")
    print(f"{'fit, ' + str(a.n_iter) + ' sweeps (s)':<34} {fa:10.3f} {fn:10.3f} {fa / fn:7.2f}")
    for m in iga:
        print(f"{'IG of ' + m + ', K = ' + str(a.samples) + ' (ms)':<34} {1e3 * iga[m]:10.2f} {1e3 * ign[m]:10.2f} "
              f"{iga[m] / ign[m]:7.2f}")
    print(f"{'recognition, all views (ms)':<34} {1e3 * ra:10.1f} {1e3 * rn:10.1f} {ra / rn:7.2f}")


if __name__ == "__main__":
    main()
