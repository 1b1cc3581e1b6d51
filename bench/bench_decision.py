"""One active-perception decision on the Experiment 1 model: compiled IG vs plain numpy, posterior sampling included.

Run ``python bench/bench_decision.py [--data DIR] [--repeats N]``. It fits the
MHDP on the authors' Experiment 1 training data (``../shared/data/
active-perception-mhdp`` by default; the paper's resampling, seed 0), then,
for object 15 seen by vision only, times with K = 5,000 posterior samples:

* the recognition (posterior sampling: 4 chains of 1,250 samples after 100 burn-in sweeps each);
* one IG evaluation of each candidate action with :func:`mhdp.infogain.information_gain`
  (the fused numba kernel) and with :func:`mhdp.infogain.information_gain_numpy`
  (a plain numpy implementation of the same estimator: the K x U log-likelihood
  matrix, ``scipy.special.logsumexp``), on the same samples and draws;
* a whole next-action decision over the three remaining actions (recognition +
  three IG evaluations), both ways.

Medians over ``--repeats`` runs (after a warm-up that compiles the kernels),
and the ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

try:
    import mhdp  # noqa: F401
except ImportError:  # running from a source checkout
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import numba

from mhdp.infogain import information_gain, information_gain_numpy
from mhdp.data import PAPER_RESAMPLE, load_dataset
from mhdp.model import MHDP
from mhdp.representation import Representation

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "active-perception-mhdp"


def median_ms(f, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(1000 * (time.perf_counter() - t0))
    return statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--samples", type=int, default=5000)
    ap.add_argument("--object", type=int, default=15, help="test object number (1-based)")
    args = ap.parse_args(argv)
    if not (args.data / "training").is_dir():
        sys.exit(f"no Experiment 1 data at {args.data}: pass --data (the authors' folder holding training/ and test/)")
    tr = load_dataset(args.data)
    te = load_dataset(args.data, split="test")
    model = MHDP(random_state=0, representation=Representation(resample=PAPER_RESAMPLE)).fit(tr)
    obs = model.prepare_observation(te.observation(args.object - 1, ["v"]), 0)
    acts = ["as", "ah", "h"]
    em = {a: [model.emissions_[a]] for a in acts}
    cnt = {a: [model.n_features(a)] for a in acts}
    K = args.samples

    def recognise():
        return model.recognize(obs, K, n_chains=4, burn_in=100, resample=False, random_state=1)

    rec = recognise()
    for a in acts:  # warm-up: compile
        information_gain(rec.samples, em[a], cnt[a], n_samples=None, random_state=0)
        information_gain_numpy(rec.samples, em[a], cnt[a], n_samples=None, random_state=0)
    r = args.repeats
    t_rec = median_ms(recognise, r)
    rows = []
    for a in acts:
        tk = median_ms(lambda: information_gain(rec.samples, em[a], cnt[a], n_samples=None, random_state=0), r)
        tn = median_ms(lambda: information_gain_numpy(rec.samples, em[a], cnt[a], n_samples=None, random_state=0), max(3, r // 3))
        e = information_gain(rec.samples, em[a], cnt[a], n_samples=None, random_state=0)
        en = information_gain_numpy(rec.samples, em[a], cnt[a], n_samples=None, random_state=0)
        rows.append((a, tk, tn, e.value, en.value, e.n_distinct))

    def decision(fn):
        rr = recognise()
        return [fn(rr.samples, em[a], cnt[a], n_samples=None, random_state=0).value for a in acts]

    t_dec = median_ms(lambda: decision(information_gain), r)
    t_dec_np = median_ms(lambda: decision(information_gain_numpy), max(3, r // 3))
    print(f"Experiment 1 model, object {args.object}, vision only, K = {K}; numba threads {numba.get_num_threads()}; "
          f"medians of {r} runs (numpy: {max(3, r // 3)})")
    print(f"recognition (posterior sampling, 4 chains): {t_rec:7.1f} ms")
    print("action  distinct  kernel ms  numpy ms  ratio   IG kernel  IG numpy")
    for a, tk, tn, v, vn, u in rows:
        print(f"{a:<6s}  {u:8d}  {tk:9.1f}  {tn:8.1f}  {tn / tk:5.1f}x  {v:9.5f}  {vn:8.5f}")
    print(f"whole decision over {len(acts)} actions, recognition included: {t_dec:7.1f} ms (numpy estimator: {t_dec_np:7.1f} ms, "
          f"ratio {t_dec_np / t_dec:.1f}x; target < 200 ms; paper: < 1 s per IG evaluation)")


if __name__ == "__main__":
    main()
