"""Tests of mhdp.infogain (information-gain estimators) and mhdp._ig_kernels."""

from __future__ import annotations

import itertools
import math

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multinomial

from mhdp import _ig_kernels
from mhdp.errors import InputError
from mhdp.infogain import (
    IGEstimate,
    exact_information_gain,
    information_gain,
    information_gain_numpy,
    n_outcomes,
)

# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def random_instance(seed, n_rows=6, n_cat=3, dims=(3,), alpha=1.0, zero_bins=False):
    rng = np.random.default_rng(seed)
    pi = rng.dirichlet(np.full(n_cat, alpha), size=n_rows)
    emissions = []
    for d in dims:
        e = rng.dirichlet(np.ones(d), size=n_cat)
        if zero_bins and d > 1:
            # knock out some bins per category (keep at least one)
            mask = rng.random((n_cat, d)) < 0.4
            mask[np.arange(n_cat), rng.integers(0, d, n_cat)] = False
            e = np.where(mask, 0.0, e)
            e /= e.sum(axis=1, keepdims=True)
        emissions.append(e)
    return pi, emissions


def count_vectors(n, d):
    return [x for x in itertools.product(range(n + 1), repeat=d) if sum(x) == n]


def brute_force_ig(pi, emissions, counts):
    """I(s; X) by direct summation with scipy.stats.multinomial."""
    pi = np.asarray(pi, float)
    s_rows = pi.shape[0]
    per_mod = [count_vectors(n, e.shape[1]) for e, n in zip(emissions, counts)]
    probs = [[pi[s] @ e / (pi[s] @ e).sum() for e in emissions] for s in range(s_rows)]
    total = 0.0
    for xs in itertools.product(*per_mod):
        pxs = np.array(
            [math.prod(multinomial.pmf(x, n, probs[s][m]) for m, (x, n) in enumerate(zip(xs, counts))) for s in range(s_rows)]
        )
        px = pxs.mean()
        for pxs_s in pxs:
            if pxs_s > 0:
                total += pxs_s / s_rows * math.log(pxs_s / px)
    return total


# ---------------------------------------------------------------------------
# exact_information_gain
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "seed,n_rows,n_cat,dims,counts,zero_bins",
    [
        (0, 3, 2, (2,), (3,), False),
        (1, 4, 3, (3,), (2,), False),
        (2, 5, 3, (2, 3), (2, 2), False),
        (3, 3, 2, (3, 2, 2), (1, 2, 3), False),
        (4, 4, 3, (3, 3), (3, 2), True),
        (5, 2, 4, (4,), (0,), False),
    ],
)
def test_exact_matches_brute_force(seed, n_rows, n_cat, dims, counts, zero_bins):
    pi, em = random_instance(seed, n_rows, n_cat, dims, zero_bins=zero_bins)
    # duplicate a row so that the weighting by multiplicity is exercised
    pi = np.vstack([pi, pi[:1]])
    got = exact_information_gain(pi, em, list(counts))
    want = brute_force_ig(pi, em, counts)
    assert got == pytest.approx(want, rel=1e-10, abs=1e-13)


def test_exact_identical_rows_is_zero():
    pi, em = random_instance(7, 1, 3, (3, 2))
    pi = np.repeat(pi, 5, axis=0)
    assert exact_information_gain(pi, em, [3, 2]) == 0.0
    est = information_gain(pi, em, [3, 2], n_samples=200, random_state=0)
    assert est == IGEstimate(0.0, 0.0, 200, 1)


def test_exact_uninformative_emissions_is_zero():
    # distinct rows, but every category emits the same distribution
    rng = np.random.default_rng(8)
    pi = rng.dirichlet(np.ones(3), size=4)
    e = np.tile(rng.dirichlet(np.ones(4)), (3, 1))
    assert abs(exact_information_gain(pi, [e], [3])) < 1e-12


@pytest.mark.parametrize("n_features", [1, 2, 4])
def test_exact_perfectly_distinguishable_rows(n_features):
    # one-hot rows over distinct categories, emissions with disjoint supports
    mult = np.array([1, 2, 3, 1])
    n_cat = 4
    pi = np.repeat(np.eye(n_cat), mult, axis=0)
    e = np.zeros((n_cat, 2 * n_cat))
    for c in range(n_cat):
        e[c, 2 * c] = 0.3
        e[c, 2 * c + 1] = 0.7
    weights = mult / mult.sum()
    entropy = float(-(weights * np.log(weights)).sum())
    assert exact_information_gain(pi, [e], [n_features]) == pytest.approx(entropy, rel=1e-12)
    # Monte Carlo: every term is log(K / c_u), the plug-in entropy of the draws
    est = information_gain(pi, [e], [n_features], n_samples=4000, random_state=1)
    assert np.isfinite(est.value) and np.isfinite(est.stderr)
    assert abs(est.value - entropy) < 4 * est.stderr + 1e-3


def test_exact_raises_above_max_outcomes():
    pi, em = random_instance(9, 3, 2, (4, 4))
    n = n_outcomes([5, 5], [4, 4])
    assert n == 56 * 56
    assert exact_information_gain(pi, em, [5, 5], max_outcomes=n) > 0
    with pytest.raises(InputError, match="max_outcomes"):
        exact_information_gain(pi, em, [5, 5], max_outcomes=n - 1)
    with pytest.raises(InputError, match="max_outcomes"):
        exact_information_gain(pi, em, [5, 5], max_outcomes=0)


def test_n_outcomes():
    assert n_outcomes([3, 2], [3, 4]) == math.comb(5, 2) * math.comb(5, 3)
    assert n_outcomes([], []) == 1
    assert n_outcomes([0, 7], [5, 1]) == 1
    assert n_outcomes([130], [25]) == math.comb(154, 24)
    with pytest.raises(InputError):
        n_outcomes([1, 2], [3])
    with pytest.raises(InputError):
        n_outcomes([-1], [3])
    with pytest.raises(InputError):
        n_outcomes([1], [0])


def test_empty_modality_set_is_zero():
    pi, _ = random_instance(10, 4, 3, ())
    assert exact_information_gain(pi, [], []) == 0.0
    assert information_gain(pi, [], [], n_samples=50, random_state=0).value == 0.0
    _, em = random_instance(10, 4, 3, (3,))
    est = information_gain(pi, em, [0], n_samples=50, random_state=0)
    assert est.value == 0.0 and est.stderr == 0.0


# ---------------------------------------------------------------------------
# Monte Carlo estimator: accuracy and standard error
# ---------------------------------------------------------------------------

INSTANCES = [
    # seed, n_rows, n_cat, dims, counts, alpha
    (11, 20, 3, (3, 4), (4, 3), 1.0),
    (12, 8, 4, (5,), (6,), 0.5),
    (13, 30, 2, (2, 2, 3), (3, 2, 2), 2.0),
]


@pytest.mark.parametrize("seed,n_rows,n_cat,dims,counts,alpha", INSTANCES)
def test_estimate_converges_to_exact(seed, n_rows, n_cat, dims, counts, alpha):
    pi, em = random_instance(seed, n_rows, n_cat, dims, alpha)
    exact = exact_information_gain(pi, em, list(counts))
    est = information_gain(pi, em, list(counts), n_samples=5000, random_state=seed)
    assert est.n_samples == 5000 and est.n_distinct == n_rows
    assert est.stderr > 0
    assert abs(est.value - exact) < 4 * est.stderr


@pytest.mark.parametrize("seed,n_rows,n_cat,dims,counts,alpha", INSTANCES[:2])
def test_bias_is_small_at_large_k(seed, n_rows, n_cat, dims, counts, alpha):
    pi, em = random_instance(seed, n_rows, n_cat, dims, alpha)
    exact = exact_information_gain(pi, em, list(counts))
    rng = np.random.default_rng(seed)
    ests = [information_gain(pi, em, list(counts), n_samples=40_000, random_state=rng) for _ in range(6)]
    mean = np.mean([e.value for e in ests])
    se_mean = math.sqrt(np.mean([e.stderr**2 for e in ests]) / len(ests))
    assert abs(mean - exact) < 4 * se_mean
    assert abs(mean - exact) < 0.01 * exact + 1e-3


def test_stderr_matches_spread_of_repeated_estimates():
    pi, em = random_instance(14, 10, 3, (4,), 1.0)
    rng = np.random.default_rng(14)
    ests = [information_gain(pi, em, [5], n_samples=500, random_state=rng) for _ in range(200)]
    values = np.array([e.value for e in ests])
    ratio = np.mean([e.stderr for e in ests]) / values.std(ddof=1)
    # an SD from 200 repeats is known to about 5% (1 sigma)
    assert 0.75 < ratio < 1.25, ratio


def _sticky_chain(pool, length, stay, rng):
    """Markov chain over the rows of ``pool`` that repeats its row with prob ``stay``."""
    idx = np.empty(length, dtype=np.int64)
    idx[0] = rng.integers(pool.shape[0])
    moves = rng.random(length) >= stay
    fresh = rng.integers(0, pool.shape[0], size=length)
    for t in range(1, length):
        idx[t] = fresh[t] if moves[t] else idx[t - 1]
    return pool[idx]


def test_chain_mode_uses_every_row_in_order():
    pool, em = random_instance(15, 12, 3, (4, 3), 1.0)
    rng = np.random.default_rng(15)
    chain = _sticky_chain(pool, 3000, 0.7, rng)
    est = information_gain(chain, em, [4, 3], n_samples=None, random_state=3)
    assert est.n_samples == 3000
    assert est.n_distinct == len(np.unique(chain, axis=0))
    # the rows of pi define the distribution of s: compare with the exact IG of the chain's rows
    exact = exact_information_gain(chain, em, [4, 3])
    assert abs(est.value - exact) < 4 * est.stderr
    # same rows, same seed, same answer; the order of the rows matters only through the stderr
    assert information_gain(chain, em, [4, 3], n_samples=None, random_state=3) == est


def test_chain_mode_stderr_reflects_autocorrelation():
    # rows that differ a lot in how informative they are, visited by a sticky chain
    rng = np.random.default_rng(17)
    pool = rng.dirichlet(np.full(3, 0.2), size=12)
    em = [rng.dirichlet(np.full(8, 0.3), size=3)]
    exact = exact_information_gain(pool, em, [20])
    ests = [
        information_gain(_sticky_chain(pool, 2500, 0.8, rng), em, [20], n_samples=None, random_state=rng)
        for _ in range(150)
    ]
    values = np.array([e.value for e in ests])
    sd = values.std(ddof=1)
    ratio = np.mean([e.stderr for e in ests]) / sd
    assert 0.75 < ratio < 1.25, ratio
    # iid draws of the same size spread much less: the chain's autocorrelation matters
    iid = [information_gain(pool, em, [20], n_samples=2500, random_state=rng).stderr for _ in range(20)]
    assert np.mean(iid) < 0.75 * sd
    assert abs(values.mean() - exact) < 4 * sd / math.sqrt(len(values)) + 0.02


# ---------------------------------------------------------------------------
# compiled kernel vs numpy reference, determinism, threads
# ---------------------------------------------------------------------------

KERNEL_CASES = [
    # seed, n_rows, n_cat, dims, counts, n_samples, zero_bins, alpha
    (20, 40, 8, (25,), (130,), 1001, False, 1.0),
    (21, 7, 3, (2,), (5,), 333, False, 1.0),  # U < 16, D < 4
    (22, 60, 5, (25, 25, 5), (80, 130, 30), 1203, False, 0.3),
    (23, 50, 4, (6, 3), (10, 4), 999, True, 1.0),  # zero probabilities
    (24, 300, 8, (25,), (130,), None, False, 5.0),  # chain mode, K = S
    (25, 19, 2, (1, 7), (3, 9), 64, False, 1.0),  # a 1-bin modality
]


@pytest.mark.parametrize("seed,n_rows,n_cat,dims,counts,n_samples,zero_bins,alpha", KERNEL_CASES)
def test_kernel_equals_numpy_reference(seed, n_rows, n_cat, dims, counts, n_samples, zero_bins, alpha):
    pi, em = random_instance(seed, n_rows, n_cat, dims, alpha, zero_bins)
    if n_samples is None:
        pi = np.repeat(pi, 3, axis=0)
    a = information_gain(pi, em, list(counts), n_samples=n_samples, random_state=seed)
    b = information_gain_numpy(pi, em, list(counts), n_samples=n_samples, random_state=seed)
    assert np.isfinite(a.value) and np.isfinite(a.stderr)
    assert a.n_samples == b.n_samples and a.n_distinct == b.n_distinct
    assert a.value == pytest.approx(b.value, rel=1e-9, abs=1e-12)
    assert a.stderr == pytest.approx(b.stderr, rel=1e-9, abs=1e-12)


def test_bit_identical_across_thread_counts():
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("needs at least 2 numba threads")
    pi, em = random_instance(30, 400, 8, (25, 5), 1.0)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = information_gain(pi, em, [130, 30], n_samples=2001, random_state=5)
        numba.set_num_threads(2)
        two = information_gain(pi, em, [130, 30], n_samples=2001, random_state=5)
    finally:
        numba.set_num_threads(old)
    assert one.value == two.value
    assert one.stderr == two.stderr
    assert one == two


def test_serial_and_parallel_kernels_are_bit_identical():
    from mhdp.infogain import _prepare

    pi, em = random_instance(32, 300, 8, (25,), 1.0)
    for k in (1003, 9001):  # 9001 rows: blocks larger than 64 (at most MAX_BLOCKS blocks)
        dr, _ = _prepare(pi, em, [130], k, 7)
        bsize = _ig_kernels.block_rows(k)
        assert bsize % 4 == 0 and -(-k // bsize) <= _ig_kernels.MAX_BLOCKS
        g1, r1 = _ig_kernels.ig_terms(dr.x, dr.lt, dr.w, dr.own, dr.n_samples, bsize)
        g2, r2 = _ig_kernels.ig_terms_serial(dr.x, dr.lt, dr.w, dr.own, dr.n_samples, bsize)
        assert np.array_equal(g1, g2) and np.array_equal(r1, r2)
        ref = information_gain_numpy(pi, em, [130], n_samples=k, random_state=7)
        assert information_gain(pi, em, [130], n_samples=k, random_state=7).value == pytest.approx(ref.value, rel=1e-9)


def test_seeds():
    pi, em = random_instance(31, 30, 4, (6,), 1.0)
    a = information_gain(pi, em, [8], n_samples=500, random_state=1)
    assert information_gain(pi, em, [8], n_samples=500, random_state=1) == a
    assert information_gain(pi, em, [8], n_samples=500, random_state=np.random.default_rng(1)) == a
    assert information_gain(pi, em, [8], n_samples=500, random_state=2).value != a.value
    rng = np.random.default_rng(3)
    assert information_gain(pi, em, [8], 500, rng).value != information_gain(pi, em, [8], 500, rng).value


def test_exp_kernel_accuracy():
    x = np.concatenate([-np.geomspace(1e-12, 707.9, 20001), [0.0, -1e-300, -707.99]])
    got = np.array([_ig_kernels.exp_nonpos(v) for v in x[::50]] + [_ig_kernels.exp_nonpos(v) for v in x[-3:]])
    want = np.exp(np.concatenate([x[::50], x[-3:]]))
    assert np.max(np.abs(got - want) / want) < 2e-15
    assert _ig_kernels.exp_nonpos(-708.5) == 0.0
    assert _ig_kernels.exp_nonpos(-1e300) == 0.0
    assert _ig_kernels.exp_nonpos(0.0) == 1.0


def test_alias_draws_follow_the_distribution():
    p = np.array([[0.5, 0.0, 0.2, 0.3, 0.0], [0.0, 0.0, 1.0, 0.0, 0.0], [0.1, 0.2, 0.3, 0.15, 0.25]])
    prob, alias = _ig_kernels.alias_tables(p)
    n_rows, n_feat = 3000, 50
    rows = np.arange(n_rows, dtype=np.int64) % 3
    out = np.zeros((n_rows, 5))
    uniforms = np.random.default_rng(0).random(n_rows * n_feat)
    _ig_kernels.draw_counts(prob, alias, rows, n_feat, uniforms, out, 0)
    assert np.all(out.sum(axis=1) == n_feat)
    for u in range(3):
        tot = out[rows == u].sum(axis=0)
        n = tot.sum()
        assert np.all(tot[p[u] == 0] == 0)
        sd = np.sqrt(n * p[u] * (1 - p[u]))
        assert np.all(np.abs(tot - n * p[u]) <= 5 * sd + 1e-9)


# ---------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------


def _ok():
    pi, em = random_instance(40, 5, 3, (4, 2))
    return pi, em, [3, 2]


@pytest.mark.parametrize("func", [information_gain, information_gain_numpy, exact_information_gain])
def test_validation_errors(func):
    pi, em, counts = _ok()
    bad_pi_nan = pi.copy()
    bad_pi_nan[1, 1] = np.nan
    bad_pi_sum = pi.copy()
    bad_pi_sum[0] *= 1.01
    bad_pi_neg = pi.copy()
    bad_pi_neg[0, :2] = [1.2, -0.2]
    bad_em_sum = [em[0] * 1.1, em[1]]
    cases = [
        ((bad_pi_nan, em, counts), "NaN"),
        ((bad_pi_sum, em, counts), "sum to 1"),
        ((bad_pi_neg, em, counts), "negative"),
        ((pi[0], em, counts), "2-D"),
        ((pi[:, :2] / pi[:, :2].sum(1, keepdims=True), em, counts), "categories"),
        ((pi, bad_em_sum, counts), "sum to 1"),
        ((pi, em, [3, -1]), ">= 0"),
        ((pi, em, [3, 2.5]), "int"),
        ((pi, em, [3]), "same length"),
        ((pi, em[0], [3]), "sequence"),
        ((pi, [em[0][:, :, None]], [3]), "2-D"),
    ]
    for args, msg in cases:
        with pytest.raises(InputError, match=msg):
            func(*args)


@pytest.mark.parametrize("func", [information_gain, information_gain_numpy])
def test_validation_of_sampling_arguments(func):
    pi, em, counts = _ok()
    for bad in (0, -3, 2.5, True, "10"):
        with pytest.raises(InputError, match="n_samples"):
            func(pi, em, counts, n_samples=bad)
    for bad in (-1, "seed", 1.5):
        with pytest.raises(InputError):
            func(pi, em, counts, n_samples=10, random_state=bad)


def test_rows_within_tolerance_are_accepted():
    pi, em, counts = _ok()
    pi2 = pi.copy()
    pi2[0] *= 1 + 5e-7
    assert np.isfinite(information_gain(pi2, em, counts, n_samples=100, random_state=0).value)
    assert exact_information_gain(pi2, em, counts) == pytest.approx(exact_information_gain(pi, em, counts), rel=1e-5)


# ---------------------------------------------------------------------------
# properties of the exact IG: non-negative, non-decreasing, submodular
# ---------------------------------------------------------------------------


@st.composite
def small_instances(draw):
    n_cat = draw(st.integers(1, 3))
    n_rows = draw(st.integers(1, 4))
    n_mod = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    alpha = draw(st.sampled_from([0.2, 1.0, 5.0]))
    pi = rng.dirichlet(np.full(n_cat, alpha), size=n_rows)
    if draw(st.booleans()) and n_rows > 1:
        pi[-1] = pi[0]  # a repeated row
    dims = [draw(st.integers(1, 3)) for _ in range(n_mod)]
    counts = [draw(st.integers(0, 3)) for _ in range(n_mod)]
    emissions = [rng.dirichlet(np.full(d, alpha), size=n_cat) for d in dims]
    if draw(st.booleans()):  # exact zeros in the emissions
        for e in emissions:
            e[e < 0.15] = 0.0
            e[e.sum(axis=1) == 0, 0] = 1.0
            e /= e.sum(axis=1, keepdims=True)
    return pi, emissions, counts


@settings(max_examples=40, deadline=None)
@given(small_instances())
def test_exact_ig_is_monotone_submodular(inst):
    pi, emissions, counts = inst
    mods = range(len(emissions))

    def f(subset):
        return exact_information_gain(pi, [emissions[m] for m in subset], [counts[m] for m in subset])

    values = {}
    for r in range(len(emissions) + 1):
        for subset in itertools.combinations(mods, r):
            values[frozenset(subset)] = f(subset)
    for a, va in values.items():
        assert va >= -1e-12
        assert va <= math.log(pi.shape[0]) + 1e-9  # I(s; X) <= H(s)
        for x in mods:
            if x in a:
                continue
            gain_a = values[a | {x}] - va
            assert gain_a >= -1e-9  # non-decreasing
            for b, vb in values.items():
                if a <= b and x not in b:
                    assert gain_a >= values[b | {x}] - vb - 1e-9  # submodular
