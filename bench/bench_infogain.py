"""Benchmark of the information-gain estimator: compiled kernel vs plain numpy.

Run ``python bench/bench_infogain.py`` (from the repository root; ``src`` is
put on the path if ``mhdp`` is not installed). It builds a realistic
instance -- C = 8 categories, posterior samples of an object's category
distribution with about 1000 distinct rows repeated in runs to 5000 rows like
a Gibbs chain -- and times :func:`mhdp.infogain.information_gain` against
:func:`mhdp.infogain.information_gain_numpy`:

* one action (d = 25 bins, N = 130 features, 'ah'-like) at K = 1000 and
  K = 5000 (K draws with replacement), and in chain mode (``n_samples=None``,
  every row once, K = S, as the model passes its samples);
* a whole decision over 3 candidate actions (d=25, N=80; d=25, N=130;
  d=5, N=30);
* the information about a label (:func:`mhdp.infogain.label_information_gain`,
  ``--labels L`` labels, a random P(label | category)) against the compiled
  category estimator on the one-action instance.

``make_instance`` and ``run`` are importable, so that ``run`` can be called on
a real model's posterior samples::

    from bench_infogain import run
    run(recognition.samples, [[E_ah], [E_vision], [E_touch]], [[130], [80], [30]], repeats=7)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

try:
    import mhdp  # noqa: F401
except ImportError:  # running from a source checkout
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import numba

from mhdp.infogain import information_gain, information_gain_numpy, label_information_gain

#: The three candidate actions of the decision benchmark: (bins, features).
DECISION_ACTIONS = ((25, 80), (25, 130), (5, 30))


def make_instance(
    n_categories=8,
    actions=((25, 130),),
    n_rows=5000,
    n_distinct=1000,
    concentration=30.0,
    seed=0,
):
    """A realistic instance: chain-like posterior samples and emission matrices.

    Parameters
    ----------
    n_categories : int
        C.
    actions : sequence of (d, N)
        One single-modality action per pair: d bins, N features.
    n_rows : int
        S, the number of posterior samples (rows of ``pi``).
    n_distinct : int
        Number of distinct rows; each is repeated in one run of consecutive
        rows (random run lengths summing to ``n_rows``), as a Gibbs chain
        whose state changes only now and then.
    concentration : float
        Rows are Dirichlet(concentration * m) around a common mean m drawn
        from Dirichlet(1): a posterior that is fairly, not fully, certain.
    seed : int

    Returns
    -------
    pi : ndarray (n_rows, n_categories)
    emissions_list : list of list of ndarray
        ``emissions_list[a]`` is the list of emission matrices of action a.
    counts_list : list of list of int
    """
    rng = np.random.default_rng(seed)
    mean = rng.dirichlet(np.ones(n_categories))
    rows = rng.dirichlet(concentration * mean + 1e-3, size=n_distinct)
    # run lengths >= 1 summing to n_rows
    cuts = np.sort(rng.choice(np.arange(1, n_rows), size=n_distinct - 1, replace=False))
    lengths = np.diff(np.concatenate([[0], cuts, [n_rows]]))
    pi = np.repeat(rows, lengths, axis=0)
    emissions_list = [[rng.dirichlet(np.full(d, 0.5), size=n_categories)] for d, _ in actions]
    counts_list = [[int(n)] for _, n in actions]
    return pi, emissions_list, counts_list


def _median_ms(func, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        func()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def _warm_up():
    pi, em, ct = make_instance(n_rows=64, n_distinct=16, actions=((5, 3),), seed=1)
    information_gain(pi, em[0], ct[0], n_samples=64, random_state=0)
    information_gain(pi, em[0], ct[0], n_samples=None, random_state=0)
    information_gain_numpy(pi, em[0], ct[0], n_samples=64, random_state=0)


def run(pi, emissions_list, counts_list, repeats=7, n_samples_list=(1000, 5000, None), seed=0, verbose=True):
    """Time both implementations on every action and on the whole decision.

    Parameters
    ----------
    pi : array_like (S, C)
        Posterior samples (rows in chain order).
    emissions_list : sequence of sequence of ndarray
        Emission matrices of each candidate action (an action may yield
        several modalities).
    counts_list : sequence of sequence of int
        Feature counts of each candidate action.
    repeats : int
        Timed calls per measurement (the median is reported).
    n_samples_list : sequence of (int or None)
        K values; None is chain mode (every row once).
    seed : int
    verbose : bool
        Print a table.

    Returns
    -------
    list of dict
        One record per (action or 'decision', K): medians in ms of the kernel
        and of numpy, their ratio, the estimate, its standard error and the
        number of distinct rows.
    """
    _warm_up()
    records = []
    labels = [" + ".join(f"d={e.shape[1]},N={n}" for e, n in zip(em, ct)) for em, ct in zip(emissions_list, counts_list)]
    for k in n_samples_list:
        per_action = []
        for label, em, ct in zip(labels, emissions_list, counts_list):
            est = information_gain(pi, em, ct, n_samples=k, random_state=seed)
            ref = information_gain_numpy(pi, em, ct, n_samples=k, random_state=seed)
            t_fast = _median_ms(lambda: information_gain(pi, em, ct, n_samples=k, random_state=seed), repeats)
            t_np = _median_ms(lambda: information_gain_numpy(pi, em, ct, n_samples=k, random_state=seed), max(3, repeats // 2))
            rec = dict(
                action=label,
                K=est.n_samples,
                mode="chain" if k is None else "iid",
                U=est.n_distinct,
                kernel_ms=t_fast,
                numpy_ms=t_np,
                ratio=t_np / t_fast,
                value=est.value,
                stderr=est.stderr,
                max_abs_diff=abs(est.value - ref.value),
            )
            per_action.append(rec)
            records.append(rec)
        if len(per_action) > 1:

            def decision(impl):
                return [impl(pi, em, ct, n_samples=k, random_state=seed) for em, ct in zip(emissions_list, counts_list)]

            t_fast = _median_ms(lambda: decision(information_gain), repeats)
            t_np = _median_ms(lambda: decision(information_gain_numpy), max(3, repeats // 2))
            records.append(
                dict(
                    action=f"decision ({len(per_action)} actions)",
                    K=per_action[0]["K"],
                    mode=per_action[0]["mode"],
                    U=max(r["U"] for r in per_action),
                    kernel_ms=t_fast,
                    numpy_ms=t_np,
                    ratio=t_np / t_fast,
                    value=float("nan"),
                    stderr=float("nan"),
                    max_abs_diff=max(r["max_abs_diff"] for r in per_action),
                )
            )
    if verbose:
        _print(records, repeats)
    return records


def _print(records, repeats):
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"numba threads: {numba.get_num_threads()}  cpus: {os.cpu_count()}  load average (1 min): {load:.2f}  "
        f"repeats: {repeats} (medians)"
    )
    head = f"{'action':<28} {'mode':<5} {'K':>6} {'U':>6} {'kernel ms':>10} {'numpy ms':>10} {'ratio':>7} {'IG':>8} {'stderr':>8} {'|diff|':>8}"
    print(head)
    print("-" * len(head))
    for r in records:
        print(
            f"{r['action']:<28} {r['mode']:<5} {r['K']:>6} {r['U']:>6} {r['kernel_ms']:>10.2f} {r['numpy_ms']:>10.2f} "
            f"{r['ratio']:>7.1f} {r['value']:>8.4f} {r['stderr']:>8.4f} {r['max_abs_diff']:>8.1e}"
        )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--distinct", type=int, default=1000, help="distinct rows among the 5000 samples")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="numba threads (default: numba's default)")
    parser.add_argument("--labels", type=int, default=10, help="labels of the label-IG comparison (default 10)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        numba.set_num_threads(args.threads)

    print("== one action ('ah'-like: d=25, N=130), C=8, S=5000 samples ==")
    pi, em, ct = make_instance(actions=((25, 130),), n_distinct=args.distinct, seed=args.seed)
    run(pi, em, ct, repeats=args.repeats, n_samples_list=(1000, 5000, None), seed=args.seed)
    print()
    print("== a decision over 3 candidate actions (d=25,N=80; d=25,N=130; d=5,N=30) ==")
    pi, em, ct = make_instance(actions=DECISION_ACTIONS, n_distinct=args.distinct, seed=args.seed)
    run(pi, em, ct, repeats=args.repeats, n_samples_list=(1000, 5000, None), seed=args.seed)
    print()
    print(f"== information about a label ({args.labels} labels) against the category, one action (d=25, N=130) ==")
    pi, em, ct = make_instance(actions=((25, 130),), n_distinct=args.distinct, seed=args.seed)
    q = np.random.default_rng(args.seed).dirichlet(np.full(args.labels, 0.3), size=pi.shape[1])
    label_information_gain(pi[:64], q, em[0], ct[0], n_samples=64, random_state=0)
    print(f"{'mode':<6} {'K':>6} {'category ms':>12} {'label ms':>10} {'ratio':>7} {'IG cat':>8} {'IG label':>9}")
    for k in (1000, 5000, None):
        t_c = _median_ms(lambda: information_gain(pi, em[0], ct[0], n_samples=k, random_state=args.seed), args.repeats)
        t_l = _median_ms(lambda: label_information_gain(pi, q, em[0], ct[0], n_samples=k, random_state=args.seed),
                         args.repeats)
        vc = information_gain(pi, em[0], ct[0], n_samples=k, random_state=args.seed).value
        vl = label_information_gain(pi, q, em[0], ct[0], n_samples=k, random_state=args.seed).value
        print(f"{'chain' if k is None else 'iid':<6} {k or pi.shape[0]:>6} {t_c:>12.2f} {t_l:>10.2f} {t_l / t_c:>7.1f} "
              f"{vc:>8.4f} {vl:>9.4f}")


if __name__ == "__main__":
    main()
