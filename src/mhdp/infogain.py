"""Information gain of a set of modalities about an object's category.

This implements the Monte Carlo approximation of Section 4.2 of Taniguchi et
al. ("Multimodal HDP-based active perception") as a pure function of the
posterior samples, independent of any sampler.

The model
---------
``pi`` is an (S, C) array whose rows are posterior samples of an object's
category distribution. A latent index ``s`` is uniform over the rows of
``pi``; given ``s``, the count vector of modality ``m`` is

    X^m ~ Multinomial(N_m, pi[s] @ emissions[m]),

independently across the modalities of the set ``A``. The information gain
(IG) of ``A`` is the mutual information ``I(s; X^A)`` in nats.

The estimator
-------------
Draw ``(z_k, X_k)``, k = 1..K, from the joint and average

    g_k = log P(X_k | z_k) - log (1/K) sum_k' P(X_k | z_k'),

reusing the same K draws in the inner mean (the paper's estimator, O(K^2)).
The multinomial coefficients cancel, so with ``logp_u`` the concatenation
over modalities of ``log(pi_u @ E_m)`` only ``a[i, u] = X_i . logp_u`` is
needed. The inner mean runs over the U *distinct* rows of ``pi`` among the
z's, with multiplicities ``c_u``: ``D_i = sum_u (c_u / K) exp(a[i, u])``;
posterior samples from a Gibbs chain repeat a lot, so the work is K x U
rather than K x K.

:func:`information_gain` runs the hot loop in compiled code
(:mod:`mhdp._ig_kernels`); :func:`information_gain_numpy` is the same
estimator in plain numpy (it materialises the K x U matrix), a test oracle and
benchmark baseline; both draw exactly the same samples for the same seed.
:func:`exact_information_gain` enumerates every outcome, for small instances.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.special import gammaln, logsumexp

from . import _ig_kernels, _resources
from ._validation import check_random_state
from .errors import InputError
from .util import one_blas_thread

__all__ = [
    "IGEstimate",
    "information_gain",
    "information_gain_numpy",
    "exact_information_gain",
    "label_information_gain",
    "exact_label_information_gain",
    "n_outcomes",
    "ROW_SUM_TOL",
    "DEFAULT_MAX_OUTCOMES",
]

#: Tolerance on the row sums of ``pi`` and of the emission matrices.
ROW_SUM_TOL = 1e-6

#: Default limit on the number of joint outcomes :func:`exact_information_gain` enumerates.
DEFAULT_MAX_OUTCOMES = 2_000_000


@dataclass(frozen=True)
class IGEstimate:
    """A Monte Carlo estimate of an information gain.

    Attributes
    ----------
    value : float
        The estimate, in nats.
    stderr : float
        Standard error of ``value`` (delta method; batch means for a chain,
        see :func:`information_gain`). It covers the Monte Carlo spread, not
        the O(1/K) bias of the nested estimator.
    n_samples : int
        K, the number of simulated (z, X) pairs.
    n_distinct : int
        Number of distinct rows of ``pi`` among the K z's (the size of the
        inner mean).
    """

    value: float
    stderr: float
    n_samples: int
    n_distinct: int


# ---------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------


def _is_int(x) -> bool:
    return isinstance(x, (numbers.Integral, np.integer)) and not isinstance(x, (bool, np.bool_))


def _check_stochastic_rows(a: np.ndarray, what: str) -> None:
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what} contains NaN or infinite values")
    if np.any(a < 0):
        raise InputError(f"{what} contains negative values")
    sums = a.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1.0) > ROW_SUM_TOL)
    if bad.size:
        r = int(bad[0])
        raise InputError(
            f"rows of {what} must sum to 1 (within {ROW_SUM_TOL:g}); row {r} sums to {sums[r]!r}"
            + (f" ({bad.size} such rows)" if bad.size > 1 else "")
        )


def _as_pi(pi) -> np.ndarray:
    try:
        arr = np.asarray(pi, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"pi must be a 2-D array of floats: {exc}") from None
    if arr.ndim != 2:
        raise InputError(f"pi must be a 2-D (S, C) array, got an array with {arr.ndim} dimension(s)")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise InputError(f"pi must have at least one row and one column, got shape {arr.shape}")
    _check_stochastic_rows(arr, "pi")
    return arr


def _as_counts(counts, n_modalities=None) -> list:
    if isinstance(counts, (str, bytes)) or not isinstance(counts, (Sequence, np.ndarray)):
        raise InputError(f"counts must be a sequence of ints, got {type(counts).__name__}")
    counts = list(np.asarray(counts).tolist()) if isinstance(counts, np.ndarray) else list(counts)
    for m, n in enumerate(counts):
        if not _is_int(n):
            raise InputError(f"counts[{m}] must be an int, got {n!r}")
        if n < 0:
            raise InputError(f"counts[{m}] must be >= 0, got {n}")
    if n_modalities is not None and len(counts) != n_modalities:
        raise InputError(
            f"emissions and counts must have the same length, got {n_modalities} emission matrices and {len(counts)} counts"
        )
    return [int(n) for n in counts]


def _as_emissions(emissions, n_categories: int, check_rows: bool = True) -> list:
    if isinstance(emissions, np.ndarray):
        if emissions.ndim == 2:
            raise InputError("emissions must be a sequence of 2-D (C, d_m) arrays; wrap a single matrix in a list")
        if emissions.ndim != 3:
            raise InputError(f"emissions must be a sequence of 2-D (C, d_m) arrays, got a {emissions.ndim}-D array")
        emissions = list(emissions)
    elif isinstance(emissions, (str, bytes)) or not isinstance(emissions, Sequence):
        raise InputError(f"emissions must be a sequence of 2-D (C, d_m) arrays, got {type(emissions).__name__}")
    out = []
    for m, e in enumerate(emissions):
        try:
            arr = np.asarray(e, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"emissions[{m}] must be a 2-D array of floats: {exc}") from None
        if arr.ndim != 2:
            raise InputError(f"emissions[{m}] must be a 2-D (C, d_m) array, got {arr.ndim} dimension(s)")
        if arr.shape[0] != n_categories:
            raise InputError(
                f"emissions[{m}] has {arr.shape[0]} rows but pi has {n_categories} columns (categories); "
                f"emission matrices must be (C, d_m) with C = {n_categories}"
            )
        if arr.shape[1] < 1:
            raise InputError(f"emissions[{m}] must have at least one column (feature bin)")
        if check_rows:
            _check_stochastic_rows(arr, f"emissions[{m}]")
        out.append(arr)
    return out


def _validate(pi, emissions, counts, check_rows=True):
    """``check_rows=False``: the emission rows are known to be distributions (a fitted model's), only shapes are checked."""
    pi = _as_pi(pi)
    ems = _as_emissions(emissions, pi.shape[1], check_rows)
    cts = _as_counts(counts, len(ems))
    return pi, ems, cts


def _as_rng(random_state):
    try:
        return check_random_state(random_state)
    except (TypeError, ValueError) as exc:
        raise InputError(str(exc)) from None


def _normalise_rows(a: np.ndarray) -> np.ndarray:
    return a / a.sum(axis=1, keepdims=True)


def _distinct_rows(a: np.ndarray):
    """Distinct rows of ``a``: ``(unique_rows, inverse)`` with ``a == unique_rows[inverse]``.

    Consecutive repeats (typical of Gibbs chains) are collapsed first, then
    the run heads are deduplicated through a byte view of each row (``-0.0``
    is turned into ``0.0`` beforehand so that equal rows have equal bytes).
    """
    a = np.ascontiguousarray(a + 0.0)
    n = a.shape[0]
    new_run = np.empty(n, dtype=bool)
    new_run[0] = True
    np.any(a[1:] != a[:-1], axis=1, out=new_run[1:])
    heads = np.flatnonzero(new_run)
    run_id = np.cumsum(new_run) - 1
    h = np.ascontiguousarray(a[heads])
    keys = h.view(np.dtype((np.void, h.dtype.itemsize * h.shape[1]))).ravel()
    _, first, inv_heads = np.unique(keys, return_index=True, return_inverse=True)
    return h[first], inv_heads.ravel()[run_id]


# ---------------------------------------------------------------------------
# Shared preparation of the Monte Carlo estimators
# ---------------------------------------------------------------------------


@dataclass
class _Draws:
    x: np.ndarray  # (K4, D) float64 counts, rows padded to a multiple of 4
    lt: np.ndarray  # (D, U) log probabilities of the distinct used rows
    w: np.ndarray  # (U,) multiplicity / K
    own: np.ndarray  # (K,) distinct row of each draw
    n_samples: int
    n_distinct: int
    chain: bool
    theta: np.ndarray | None = None  # (U, C) the distinct used rows of pi, normalised


def _prepare(pi, emissions, counts, n_samples, random_state, check_rows=True):
    """Validate, draw the K (z, X) pairs and build the kernel inputs.

    Returns ``(draws, trivial)``; ``trivial`` is an :class:`IGEstimate` when
    the answer is exactly 0 (no features, or a single distinct row) and
    ``draws`` is then None.
    """
    pi, ems, cts = _validate(pi, emissions, counts, check_rows)
    if n_samples is not None and (not _is_int(n_samples) or n_samples < 1):
        raise InputError(f"n_samples must be a positive int or None, got {n_samples!r}")
    rng = _as_rng(random_state)
    n_rows = pi.shape[0]
    chain = n_samples is None
    k = n_rows if chain else int(n_samples)

    rows, inv = _distinct_rows(pi)
    if chain:
        z = inv
    else:
        z = inv[rng.integers(0, n_rows, size=k)]
    used, own = np.unique(z, return_inverse=True)
    own = np.ascontiguousarray(own.ravel(), dtype=np.int64)
    n_u = used.size
    active = [(e, n) for e, n in zip(ems, cts) if n > 0]
    if n_u == 1 or not active:
        return None, IGEstimate(0.0, 0.0, k, int(n_u))

    dims = [e.shape[1] for e, _ in active]
    d_tot = sum(dims)
    k4 = -(-k // 4) * 4
    _check_memory(k, k4, n_u, active)
    theta = _normalise_rows(rows[used])
    w = np.bincount(own, minlength=n_u) / k
    x = np.zeros((k4, d_tot))
    lt = np.empty((d_tot, n_u))
    off = 0
    # the same mixture probabilities whatever BLAS's thread count; one context for all the parts (a modality of
    # many variables is one part per variable, and entering the context costs about as much as a small product)
    with one_blas_thread():
        probs = [_normalise_rows(theta @ _normalise_rows(e)) for e, _ in active]
    for (e, n), d, p in zip(active, dims, probs):
        prob, alias = _ig_kernels.alias_tables(p)
        uniforms = rng.random(k * n)
        _ig_kernels.draw_counts(prob, alias, own, n, uniforms, x, off)
        with np.errstate(divide="ignore"):
            logp = np.log(p)
        logp[p <= 0.0] = _ig_kernels.LOG_ZERO
        lt[off : off + d] = logp.T
        off += d
    return _Draws(x, lt, w, own, k, int(n_u), chain, theta), None


def _ig_bytes(k: int, k4: int, n_u: int, active) -> int:
    """Bytes :func:`_prepare` and the kernel allocate: the (K4, D) draws, the (D, U) log probabilities and the
    mixtures, and for the largest part its alias tables and its K * N uniforms (one part at a time)."""
    d_tot = sum(e.shape[1] for e, _ in active)
    part = max(24 * n_u * e.shape[1] + 8 * k * n for e, n in active)
    return 8 * k4 * d_tot + 16 * d_tot * n_u + part + 8 * (_ig_kernels.MAX_BLOCKS + 4) * n_u + 32 * k


def _check_memory(k: int, k4: int, n_u: int, active) -> None:
    """Refuse (InputError, before anything is allocated) an estimate that would not fit in the memory budget."""
    need = _ig_bytes(k, k4, n_u, active)
    if need > _resources.SMALL and need > _resources.memory_budget():
        bins = sum(e.shape[1] for e, _ in active)
        most = max(n for _, n in active)
        raise InputError(
            f"the information gain of {len(active)} modality part(s) ({bins} bins, up to {most} features a virtual "
            f"observation) from K = {k} samples would need about {_resources.gib(need)} of memory, more than "
            f"{_resources.describe_budget()}: lower the posterior samples (n_samples / --samples) or the features "
            "of a virtual observation (the model's resample N^m)")


def _stderr(phi: np.ndarray, chain: bool, n_batches: int | None = None) -> float:
    """Standard error of ``mean(phi)``: iid formula, or batch means for a chain."""
    k = phi.size
    if k < 2:
        return float("nan")
    if not chain:
        return float(np.std(phi, ddof=1) / math.sqrt(k))
    n_batches = max(2, math.isqrt(k) if n_batches is None else min(int(n_batches), k))
    bounds = np.linspace(0, k, n_batches + 1).round().astype(np.int64)
    sizes = np.diff(bounds)
    means = np.add.reduceat(phi, bounds[:-1]) / sizes
    var = np.sum(sizes * (means - phi.mean()) ** 2) / (n_batches - 1)
    return float(math.sqrt(var / k))


def _finish(dr: _Draws, g: np.ndarray, r: np.ndarray, n_batches: int | None = None) -> IGEstimate:
    phi = g - r[dr.own]
    return IGEstimate(float(np.mean(g)), _stderr(phi, dr.chain, n_batches), dr.n_samples, dr.n_distinct)


# ---------------------------------------------------------------------------
# Public estimators
# ---------------------------------------------------------------------------


def information_gain(pi, emissions, counts, n_samples=5000, random_state=None, *, n_batches=None) -> IGEstimate:
    """Monte Carlo estimate of the information gain ``I(s; X^A)`` (nats).

    Parameters
    ----------
    pi : array_like, shape (S, C)
        Posterior samples of the object's category distribution, one per
        row (finite, non-negative, rows summing to 1 within ``ROW_SUM_TOL``;
        they are renormalised).
    emissions : sequence of array_like, each (C, d_m)
        Row-stochastic emission matrix of each modality of the set A.
    counts : sequence of int
        N_m >= 0, the number of features each modality yields (same length as
        ``emissions``).
    n_samples : int or None, default 5000
        K. An int draws K row indices uniformly with replacement
        (``rng.integers``); ``None`` uses every row of ``pi`` once, in the
        given order (K = S), for consecutive MCMC samples.
    random_state : None, int or numpy.random.Generator
        Source of randomness.
    n_batches : int, optional
        With ``n_samples=None``: the number of contiguous batches of the
        batch-means standard error (default ``floor(sqrt(K))``). Fewer,
        longer batches follow a longer autocorrelation; the model passes
        batches aligned to its chains.

    Returns
    -------
    IGEstimate
        ``value`` is ``mean_k g_k`` with
        ``g_k = a[k, u_k] - log sum_u (c_u / K) exp(a[k, u])`` over the U
        distinct rows ``u`` of ``pi`` among the draws.

    Notes
    -----
    *Draws.* After the row indices (int ``n_samples`` only), each modality in
    turn draws ``K * N_m`` uniforms (``rng.random``); the features of draw k
    are categorical draws from ``pi[z_k] @ E_m`` by Walker's alias method,
    one uniform per feature. This is an exact multinomial draw, about ten
    times faster than ``Generator.multinomial`` with (K, d) probabilities.
    Modalities with ``N_m = 0`` draw nothing.

    *Standard error.* The K terms are not independent: every z enters every
    inner mean. The influence function of the estimator at draw k is
    ``phi_k = g_k - r_{u_k}`` (up to a constant), where
    ``r_u = (1/K) sum_i exp(a[i, u]) / D_i`` is the derivative of the inner
    means with respect to the weight of row u. For iid draws (int
    ``n_samples``) ``stderr = sd(phi) / sqrt(K)``. For ``n_samples=None``
    the rows come in chain order and are autocorrelated, so ``stderr`` is
    the batch-means standard error of ``mean(phi)`` over ``n_batches``
    (default ``floor(sqrt(K))``) contiguous batches (at least 2), which reflects the chain's
    autocorrelation (for batches longer than it). The standard error does
    not include the estimator's O(1/K) downward bias.

    *Zero probabilities.* ``log 0`` is stored as ``-1e250`` (see
    :data:`mhdp._ig_kernels.LOG_ZERO`): ``0 * log 0`` is then 0, while a row
    that gives probability zero to an observed feature gets a log likelihood
    near ``-1e250`` whose contribution to the inner mean is exactly 0. No
    NaN arises.

    Degenerate cases are exact: with no features at all (every ``N_m = 0``
    or no modality) or a single distinct row among the draws the value is
    0 with standard error 0.

    *Threads.* Problems with K * U * D >= ``PARALLEL_MIN_WORK`` multiply-adds
    (see :mod:`mhdp._ig_kernels`) use numba's threads; the result is
    bit-identical for any number of threads. On a machine whose cores are
    busy with other work, waking threads can cost more than it saves;
    ``numba.set_num_threads(1)`` then helps.
    """
    return _information_gain_terms(pi, emissions, counts, n_samples, random_state, n_batches)[0]


def _information_gain_terms(pi, emissions, counts, n_samples=5000, random_state=None, n_batches=None, check_rows=True):
    """:func:`information_gain` and its K influence terms ``phi_k`` (None when the answer is exact).

    With ``n_samples=None`` the terms come in the row order of ``pi`` (chain
    order), so two estimates from the same rows can be paired: the standard
    error of a difference of gains is that of the difference of their terms. ``check_rows=False`` skips checking
    that the emission rows are distributions (a fitted model's emissions, called by :mod:`mhdp.active`).
    """
    dr, trivial = _prepare(pi, emissions, counts, n_samples, random_state, check_rows)
    if trivial is not None:
        return trivial, None
    g, r = _ig_kernels.compute_terms(dr.x, dr.lt, dr.w, dr.own, dr.n_samples)
    phi = g - r[dr.own]
    return IGEstimate(float(np.mean(g)), _stderr(phi, dr.chain, n_batches), dr.n_samples, dr.n_distinct), phi


def information_gain_numpy(pi, emissions, counts, n_samples=5000, random_state=None) -> IGEstimate:
    """:func:`information_gain` in plain numpy (reference implementation).

    Same arguments, same draws for the same seed, same result up to rounding
    (about 1e-12 relative). It materialises the (K, U) matrix ``a`` (8 K U
    bytes) and uses :func:`scipy.special.logsumexp`; it is the test oracle
    of the compiled kernel and the benchmark baseline.
    """
    dr, trivial = _prepare(pi, emissions, counts, n_samples, random_state)
    if trivial is not None:
        return trivial
    k = dr.n_samples
    a = dr.x[:k] @ dr.lt
    log_d = logsumexp(a, axis=1, b=dr.w)
    g = a[np.arange(k), dr.own] - log_d
    a -= log_d[:, None]
    np.exp(a, out=a)
    r = a.sum(axis=0) / k
    return _finish(dr, g, r)


# ---------------------------------------------------------------------------
# Exact information gain by enumeration
# ---------------------------------------------------------------------------


def n_outcomes(counts, dims) -> int:
    """Number of joint outcomes of the count vectors of several modalities.

    Modality m with N_m features over d_m bins has ``comb(N_m + d_m - 1,
    d_m - 1)`` possible count vectors; the joint number is the product.

    Parameters
    ----------
    counts : sequence of int
        N_m >= 0 for each modality.
    dims : sequence of int
        d_m >= 1 for each modality.

    Returns
    -------
    int
    """
    cts = _as_counts(counts)
    if isinstance(dims, (str, bytes)) or not isinstance(dims, (Sequence, np.ndarray)):
        raise InputError(f"dims must be a sequence of ints, got {type(dims).__name__}")
    dims = list(np.asarray(dims).tolist()) if isinstance(dims, np.ndarray) else list(dims)
    if len(dims) != len(cts):
        raise InputError(f"counts and dims must have the same length, got {len(cts)} and {len(dims)}")
    total = 1
    for m, (n, d) in enumerate(zip(cts, dims)):
        if not _is_int(d) or d < 1:
            raise InputError(f"dims[{m}] must be an int >= 1, got {d!r}")
        total *= math.comb(n + int(d) - 1, int(d) - 1)
    return total


def _compositions(n: int, d: int) -> np.ndarray:
    """All count vectors of ``n`` features over ``d`` bins, shape (comb(n+d-1, d-1), d)."""
    # table[t] = all compositions of t into the current number of parts
    table = [np.array([[t]], dtype=np.int64) for t in range(n + 1)]
    for parts in range(2, d + 1):
        new = []
        for t in range(n + 1):
            blocks = []
            for first in range(t, -1, -1):
                rest = table[t - first]
                blocks.append(np.column_stack([np.full(rest.shape[0], first, dtype=np.int64), rest]))
            new.append(np.concatenate(blocks, axis=0))
        table = new
        if parts == d:
            break
    return table[n]


def _log_pmf_table(n: int, p: np.ndarray) -> np.ndarray:
    """``log Multinomial(x; n, p_u)`` for every row u of ``p`` (U, d) and count vector x: (U, n_x).

    ``log 0`` is replaced by :data:`mhdp._ig_kernels.LOG_ZERO`, so an
    impossible outcome gets a log pmf near ``-1e250`` (pmf exactly 0 after
    exponentiation) and ``0 * log 0`` is 0.
    """
    xs = _compositions(n, p.shape[1]).astype(np.float64)
    log_coef = gammaln(n + 1.0) - gammaln(xs + 1.0).sum(axis=1)
    with np.errstate(divide="ignore"):
        logp = np.log(p)
    logp[p <= 0.0] = _ig_kernels.LOG_ZERO
    return logp @ xs.T + log_coef[None, :]


def _exact_setup(pi, emissions, counts, max_outcomes, name):
    """The common part of the exact estimators.

    Returns ``(w, theta, tables, total)`` -- the distinct rows' weights, the
    normalised distinct rows, each active modality's log pmf table (U, n_x)
    and the number of joint outcomes -- or None when the answer is exactly 0.
    """
    pi, ems, cts = _validate(pi, emissions, counts)
    if not _is_int(max_outcomes) or max_outcomes < 1:
        raise InputError(f"max_outcomes must be a positive int, got {max_outcomes!r}")
    total = n_outcomes(cts, [e.shape[1] for e in ems])
    if total > max_outcomes:
        raise InputError(
            f"{name} would enumerate {total} joint outcomes, more than max_outcomes={max_outcomes}; "
            "raise max_outcomes or use the Monte Carlo estimator"
        )
    rows, inv = _distinct_rows(pi)
    w = np.bincount(inv, minlength=rows.shape[0]) / pi.shape[0]
    active = [(e, n) for e, n in zip(ems, cts) if n > 0]
    if rows.shape[0] == 1 or not active:
        return None
    theta = _normalise_rows(rows)
    tables = [_log_pmf_table(n, _normalise_rows(theta @ _normalise_rows(e))) for e, n in active]
    return w, theta, tables, total


def exact_information_gain(pi, emissions, counts, max_outcomes=DEFAULT_MAX_OUTCOMES) -> float:
    """Exact ``I(s; X^A)`` (nats) by enumerating every outcome.

    ``sum_x sum_s (1/S) P(x|s) log(P(x|s) / P(x))`` with ``P(x|s)`` the product
    over modalities of multinomial pmfs (computed in log space with
    :func:`scipy.special.gammaln`) and ``P(x) = (1/S) sum_s P(x|s)``; rows of
    ``pi`` that are equal are merged (weighted by multiplicity).

    Parameters
    ----------
    pi, emissions, counts
        As in :func:`information_gain`.
    max_outcomes : int, default 2_000_000
        Limit on the number of joint outcomes (``n_outcomes(counts, dims)``);
        the work is about (distinct rows) x (outcomes).

    Returns
    -------
    float

    Raises
    ------
    InputError
        On bad input, or if the instance has more than ``max_outcomes`` joint
        outcomes.
    """
    setup = _exact_setup(pi, emissions, counts, max_outcomes, "exact_information_gain")
    if setup is None:
        return 0.0
    w, theta, tables, total = setup
    shape = tuple(t.shape[1] for t in tables)
    log_w = np.log(w)[:, None]
    n_u = w.shape[0]
    chunk = max(1, (1 << 20) // n_u)
    parts = []
    with np.errstate(under="ignore"):
        for start in range(0, total, chunk):
            flat = np.arange(start, min(total, start + chunk))
            idx = np.unravel_index(flat, shape)
            logp = tables[0][:, idx[0]]
            for t, ix in zip(tables[1:], idx[1:]):
                logp = logp + t[:, ix]
            log_px = logsumexp(logp + log_w, axis=0)
            term = np.exp(logp) * (logp - log_px[None, :])
            parts.append(float(np.sum(w @ term)))
    return float(math.fsum(parts))


# ---------------------------------------------------------------------------
# Information gain about a label
# ---------------------------------------------------------------------------

#: Rows of ``x`` handled at a time by :func:`label_information_gain` (bounds the (rows, U) temporaries).
LABEL_BLOCK_ROWS = 256


def _as_label_prob(label_prob, n_categories: int) -> np.ndarray:
    try:
        q = np.asarray(label_prob, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"label_prob must be a 2-D array of floats: {exc}") from None
    if q.ndim != 2 or q.shape[0] != n_categories or q.shape[1] < 1:
        raise InputError(f"label_prob must be a (C, L) array with C = {n_categories} (the columns of pi), "
                         f"got shape {q.shape}")
    _check_stochastic_rows(q, "label_prob")
    return _normalise_rows(q)


def _label_terms(dr: _Draws, q: np.ndarray):
    """Values ``h_k`` and influence terms ``phi_k`` of the label estimator (see :func:`label_information_gain`)."""
    from scipy import sparse

    k = dr.n_samples
    qu = _normalise_rows(dr.theta @ q)  # (U, L): P(l | row u)
    w = dr.w
    pl = w @ qu  # (L,) P(l) under the draws' rows
    keep = pl > 0.0  # a label no drawn row can have takes no part
    qu, pl = qu[:, keep], pl[keep]
    wq = w[:, None] * qu
    with np.errstate(divide="ignore"):
        log_q, log_pl = np.log(qu), np.log(pl)
    x = dr.x[:k]
    nnz = np.count_nonzero(x)
    if x.shape[1] > 4 * max(1.0, nnz / max(k, 1)):  # sparse rows (few of many bins): sparse products
        x = sparse.csr_matrix(x)
    h = np.empty(k)
    r = np.zeros(dr.n_distinct)
    for s in range(0, k, LABEL_BLOCK_ROWS):
        e = min(k, s + LABEL_BLOCK_ROWS)
        la = np.asarray(x[s:e] @ dr.lt)  # (b, U) log P(X_i | u) up to the multinomial coefficient
        mx = la.max(axis=1, keepdims=True)
        a = la - mx  # every shift cancels below (sum_l q_il = 1)
        a[a < _ig_kernels._EXP_MIN] = -np.inf  # exactly 0, as in the kernel: subnormals would slow every pass
        np.exp(a, out=a)
        d = a @ w  # (b,) >= w of the maximising row
        n = a @ wq  # (b, L)
        qi = qu[dr.own[s:e]]
        pos = qi > 0.0
        with np.errstate(divide="ignore"):
            log_n = np.log(n)
        # N_il underflowed where the label's rows are all far below the best row: redo those rows in log space
        for i in np.flatnonzero(np.any(pos & (n < 1e-280), axis=1)):
            log_n[i] = logsumexp(la[i][:, None] - mx[i] + log_q, axis=0, b=w[:, None])
        with np.errstate(invalid="ignore"):  # 0 * -inf where q_il = 0, masked
            h[s:e] = np.sum(np.where(pos, qi * (log_n - log_pl), 0.0), axis=1) - np.log(d)
        # derivative of the inner means with respect to the weight of row u, summed over these draws:
        # sum_i [sum_l q_il q_ul A_iu / N_il - sum_l q_il q_ul / P_l - A_iu / D_i]
        with np.errstate(under="ignore", over="ignore", invalid="ignore"):
            ratio = np.where(pos, qi * np.exp(-log_n), 0.0)  # q_il / N_il (shifted), 0 where q_il = 0
            big = ~np.isfinite(ratio).all(axis=1) | (np.where(pos, -log_n, 0.0).max(axis=1) > 600.0)
        ok = ~big
        # sum_i A_iu sum_l ratio_il q_ul = sum_l q_ul (A^T ratio)_ul: a (U, L) product, not a (b, U) one
        r += np.sum(qu * (a[ok].T @ ratio[ok]), axis=1)
        for i in np.flatnonzero(big):  # the same in log space
            with np.errstate(divide="ignore"):
                t = np.where(pos[i], np.log(np.where(pos[i], qi[i], 1.0)) - log_n[i], -np.inf)
            r += np.exp(logsumexp(la[i][:, None] - mx[i] + log_q + t[None, :], axis=1))
        r -= (qi.sum(axis=0) / pl) @ qu.T + a.T @ (1.0 / d)
    r /= k
    return h, h + r[dr.own]


def label_information_gain(pi, label_prob, emissions, counts, n_samples=5000, random_state=None, *,
                           n_batches=None) -> IGEstimate:
    """Monte Carlo estimate of ``I(L; X^A)``, the information gain about a label (nats).

    The label ``L`` of the object depends on its category distribution only:
    ``P(L = l | s) = (pi[s] @ label_prob)[l]``, and ``X^A`` is drawn from
    ``pi[s]`` as in :func:`information_gain`; so ``L`` and ``X^A`` are
    independent given ``s`` and ``I(L; X^A) <= I(s; X^A)``. This is the
    objective of a user whose categories are finer than the labels (one
    label spread over several categories): information that only tells two
    categories of the same label apart is worth nothing here.

    Parameters
    ----------
    pi, emissions, counts, n_samples, random_state, n_batches
        As in :func:`information_gain`; the same seed draws the same
        ``(z_k, X_k)`` pairs, so the two estimates can be compared draw by draw.
    label_prob : array_like, shape (C, L)
        ``P(l | category k)``, rows summing to 1 (see
        :func:`mhdp.labels.label_table`).

    Returns
    -------
    IGEstimate

    Notes
    -----
    With ``A_iu = P(X_i | u)`` over the U distinct rows of the draws (weights
    ``w_u``), ``q_ul = P(l | u)``, ``D_i = sum_u w_u A_iu``,
    ``N_il = sum_u w_u q_ul A_iu`` and ``P_l = sum_u w_u q_ul``, the estimate
    is the mean of ``h_i = sum_l q_{u_i l} (log N_il - log P_l) - log D_i``:
    the paper's estimator with ``P(X | l)`` estimated from the same draws,
    Rao-Blackwellised over the label of each draw. The standard error is that
    of the influence terms ``h_i + r_{u_i}`` with ``r_u`` the derivative of
    the inner means with respect to ``w_u`` (iid draws: ``sd / sqrt(K)``;
    chain order: batch means). When every row of ``pi`` is one-hot and
    ``label_prob`` is the identity, it equals :func:`information_gain`. The work is K x U x (features + L) in numpy,
    in blocks of :data:`LABEL_BLOCK_ROWS` draws.
    """
    return _label_information_gain_terms(pi, label_prob, emissions, counts, n_samples, random_state, n_batches)[0]


def _label_information_gain_terms(pi, label_prob, emissions, counts, n_samples=5000, random_state=None,
                                  n_batches=None, check_rows=True):
    """:func:`label_information_gain` and its influence terms (None when exact); cf. :func:`_information_gain_terms`."""
    q = _as_label_prob(label_prob, _as_pi(pi).shape[1])
    dr, trivial = _prepare(pi, emissions, counts, n_samples, random_state, check_rows)
    if trivial is not None:
        return trivial, None
    with one_blas_thread():  # BLAS threads would change the rounding of the products
        h, phi = _label_terms(dr, q)
    return IGEstimate(float(np.mean(h)), _stderr(phi, dr.chain, n_batches), dr.n_samples, dr.n_distinct), phi


def exact_label_information_gain(pi, label_prob, emissions, counts, max_outcomes=DEFAULT_MAX_OUTCOMES) -> float:
    """Exact ``I(L; X^A)`` (nats) by enumerating every outcome (cf. :func:`exact_information_gain`).

    ``sum_x sum_s (1/S) P(x|s) sum_l P(l|s) log(P(x|l) / P(x))`` with
    ``P(x|l) = sum_s P(s|l) P(x|s)``.
    """
    q = _as_label_prob(label_prob, _as_pi(pi).shape[1])
    setup = _exact_setup(pi, emissions, counts, max_outcomes, "exact_label_information_gain")
    if setup is None:
        return 0.0
    w, theta, tables, total = setup
    qu = _normalise_rows(theta @ q)
    pl = w @ qu
    qu, pl = qu[:, pl > 0], pl[pl > 0]
    shape = tuple(t.shape[1] for t in tables)
    idx = np.unravel_index(np.arange(total), shape)
    logp = tables[0][:, idx[0]]
    for t, ix in zip(tables[1:], idx[1:]):
        logp = logp + t[:, ix]
    with np.errstate(under="ignore"):
        px_u = np.exp(logp)  # (U, X)
        px = w @ px_u
        px_l = ((w[:, None] * qu) / pl).T @ px_u  # (L, X): P(x | l)
        with np.errstate(divide="ignore", invalid="ignore"):
            # where P(x|u) q_ul > 0, P(x|l) >= P(u|l) P(x|u) > 0
            ratio = np.log(px_l[:, None, :]) - np.log(px[None, None, :])
            live = (px_u[None, :, :] > 0) & (qu.T[:, :, None] > 0)
            ratio = np.where(live, ratio, 0.0)
        # sum_u w_u sum_l q_ul sum_x P(x|u) log(P(x|l)/P(x))
        term = np.einsum("u,ul,ux,lux->", w, qu, px_u, ratio)
    return float(term)
