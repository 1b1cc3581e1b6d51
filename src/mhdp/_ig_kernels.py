"""Compiled kernels of the information-gain estimator (:mod:`mhdp.infogain`).

Three kernels, all compiled with numba and all deterministic: every output
element is computed by one fixed sequence of floating-point operations that
does not depend on how many threads numba uses, so results are bit-identical
for any ``numba.get_num_threads()``.

* :func:`alias_tables` and :func:`draw_counts` draw multinomial count vectors
  (Walker's alias method, one uniform per feature).
* :func:`ig_terms` is the hot loop of the estimator: for every simulated
  observation ``X_i`` it forms ``a[i, u] = sum_x X_i[x] log p_u[x]`` for all
  distinct rows ``u``, the weighted log-sum-exp over ``u`` and the per-row
  term ``g_i``, and accumulates the column sums ``r_u`` needed by the
  standard error, without ever materialising the ``K x U`` matrix.

Notes
-----
Precision: everything is float64. Count vectors are stored as float64 (they
are small integers, hence exact).

The exponential is a polynomial one (:func:`exp_nonpos`): numba vectorises
``math.exp`` only through Intel SVML, which is usually not installed, and a
scalar libm call per element would dominate the run time. It is accurate to a
few ulps (relative error below 2e-15) and lets LLVM vectorise the fused
exp-and-sum loop.

Threads work on blocks of rows whose size depends only on K
(:func:`block_rows`: 64 rows, more when K > 64 * ``MAX_BLOCKS``), never on
the thread count. The column sums ``r_u`` are accumulated per block (one
partial row per block, at most ``MAX_BLOCKS`` x U floats) and the partial rows
are added in block order, so thread scheduling never changes a result.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.extending import intrinsic

__all__ = [
    "BLOCK_ROWS",
    "MAX_BLOCKS",
    "block_rows",
    "LOG_ZERO",
    "PARALLEL_MIN_WORK",
    "exp_nonpos",
    "alias_tables",
    "draw_counts",
    "ig_terms",
    "ig_terms_serial",
    "compute_terms",
]

#: Rows of simulated observations handled as one unit of parallel work
#: (a multiple of 4), unless K is so large that there would be more than
#: ``MAX_BLOCKS`` blocks. Never derived from the thread count.
BLOCK_ROWS = 64

#: Upper bound on the number of blocks, which bounds the memory of the
#: per-block partial sums to ``MAX_BLOCKS * U`` floats.
MAX_BLOCKS = 128

#: Stand-in for ``log 0``. A zero probability is stored as this large but
#: finite negative number instead of ``-inf`` so that ``0 * log 0`` is 0 (no
#: NaN) while any observed feature in a zero-probability bin drives the log
#: likelihood to about ``-1e250``, whose exponential (relative to the row
#: maximum) is exactly 0, as it should be. Exact as long as the number of
#: features is below ~1e57.
LOG_ZERO = -1.0e250

#: Below this many multiply-adds (K * U * D) :func:`compute_terms` runs the
#: serial kernel: waking threads costs more than it saves (and can cost
#: milliseconds when the cores are busy). Both kernels give identical bits.
PARALLEL_MIN_WORK = 10_000_000

_INV_LN2 = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # high part of ln 2, trailing zero bits
_LN2_LO = 1.90821492927058770002e-10  # ln 2 - _LN2_HI
_EXP_MIN = -708.0  # below this exp(x) < 3.3e-308; returned as exactly 0

# fast-math flags without 'reassoc': the range reduction of exp_nonpos must
# not be re-associated (x - k*ln2_hi - k*ln2_lo), the rest may be contracted.
_FM_EXP = {"nnan", "ninf", "nsz", "arcp", "contract"}
_FM = True


@intrinsic
def _bits_as_float64(typingctx, x):
    """Reinterpret the bits of an int64 as a float64 (vectorisable)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@njit(fastmath=_FM_EXP, cache=True)
def exp_nonpos(x):
    """``exp(x)`` for ``x <= 0`` (values below -708 give exactly 0).

    Range reduction ``x = k ln2 + r`` with ``|r| <= ln2 / 2`` (ln 2 split in a
    high and a low part), degree-12 Taylor polynomial for ``exp(r)``
    (truncation error below 2e-16), and ``2**k`` built from its exponent bits.
    Accurate to a few ulps over the whole range; branch-free, so that loops
    calling it vectorise.
    """
    under = x < _EXP_MIN
    x = max(x, _EXP_MIN)
    kf = np.floor(x * _INV_LN2 + 0.5)
    r = (x - kf * _LN2_HI) - kf * _LN2_LO
    p = 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    scale = _bits_as_float64((np.int64(kf) + 1023) << 52)
    res = p * scale
    return 0.0 if under else res


# ---------------------------------------------------------------------------
# Multinomial draws
# ---------------------------------------------------------------------------


@njit(cache=True)
def alias_tables(p):
    """Walker alias tables of the rows of ``p`` (U, d), Vose's construction.

    Returns ``(prob, alias)``, both (U, d): a draw picks a column ``j``
    uniformly, keeps it with probability ``prob[u, j]`` and otherwise takes
    ``alias[u, j]``. Zero-probability columns get ``prob = 0`` so they are
    never drawn.
    """
    n_rows, d = p.shape
    prob = np.zeros((n_rows, d))
    alias = np.zeros((n_rows, d), dtype=np.int64)
    scaled = np.empty(d)
    small = np.empty(d, dtype=np.int64)
    large = np.empty(d, dtype=np.int64)
    for u in range(n_rows):
        n_small = 0
        n_large = 0
        best = 0
        for j in range(d):
            scaled[j] = p[u, j] * d
            if p[u, j] > p[u, best]:
                best = j
            alias[u, j] = j
        # zero-probability columns are pushed last so that they are paired
        # first (they are popped from the top of the stack)
        for j in range(d):
            if scaled[j] >= 1.0:
                large[n_large] = j
                n_large += 1
            elif scaled[j] > 0.0:
                small[n_small] = j
                n_small += 1
        for j in range(d):
            if scaled[j] <= 0.0:
                small[n_small] = j
                n_small += 1
        while n_small > 0 and n_large > 0:
            n_small -= 1
            s = small[n_small]
            n_large -= 1
            big = large[n_large]
            prob[u, s] = scaled[s]
            alias[u, s] = big
            scaled[big] = (scaled[big] + scaled[s]) - 1.0
            if scaled[big] < 1.0:
                small[n_small] = big
                n_small += 1
            else:
                large[n_large] = big
                n_large += 1
        # leftovers hold (up to rounding) a full column each
        for t in range(n_large):
            prob[u, large[t]] = 1.0
        for t in range(n_small):
            j = small[t]
            if p[u, j] > 0.0:
                prob[u, j] = 1.0
            else:
                prob[u, j] = 0.0
                alias[u, j] = best
    return prob, alias


@njit(cache=True, boundscheck=False)
def draw_counts(prob, alias, rows, n_features, uniforms, out, offset):
    """Add multinomial count vectors to ``out[:, offset:offset + d]``.

    Row ``i`` of ``out`` receives ``n_features`` categorical draws from the
    alias tables of distinct row ``rows[i]``, using the uniforms
    ``uniforms[i * n_features:(i + 1) * n_features]`` (one per feature);
    ``out`` must be zero in those columns beforehand. Serial: it takes a few
    milliseconds at most, less than what waking threads can cost on a busy
    machine.
    """
    d = prob.shape[1]
    n = rows.shape[0]
    for i in range(n):
        u = rows[i]
        pu = prob[u]
        au = alias[u]
        o = out[i]
        base = i * n_features
        for t in range(n_features):
            v = uniforms[base + t] * d
            j = min(int(v), d - 1)
            # keep = 1 if v - j < pu[j] else 0, computed without a compare:
            # pu[j] - (v - j) lies in (-1, 1], so its ceiling is 0 or 1. A
            # data-dependent branch here mispredicts half the time (LLVM turns
            # the select into one), which made this loop 3x slower.
            keep = np.int64(np.ceil(pu[j] - (v - j)))
            alt = au[j]
            j = alt + keep * (j - alt)
            o[offset + j] += 1.0


# ---------------------------------------------------------------------------
# The estimator's hot loop
# ---------------------------------------------------------------------------


@njit(fastmath=_FM, cache=True, boundscheck=False)
def _products4(x, i, lt, buf):
    """``buf[r, :] = x[i + r, :] @ lt`` for r = 0..3 (``lt`` is (D, U)).

    Four rows at a time and four features per pass, so that each loaded
    element of ``lt`` feeds 16 multiply-adds; the inner loops run over the U
    distinct rows (contiguous, vectorised). A remainder of 1-3 features is
    done one feature per pass.
    """
    dp, n_u = lt.shape
    n4 = (dp // 4) * 4
    b0 = buf[0]
    b1 = buf[1]
    b2 = buf[2]
    b3 = buf[3]
    x0 = x[i]
    x1 = x[i + 1]
    x2 = x[i + 2]
    x3 = x[i + 3]
    if n4 == 0:
        for u in range(n_u):
            b0[u] = 0.0
            b1[u] = 0.0
            b2[u] = 0.0
            b3[u] = 0.0
    for c in range(0, n4, 4):
        p00 = x0[c]
        p01 = x0[c + 1]
        p02 = x0[c + 2]
        p03 = x0[c + 3]
        p10 = x1[c]
        p11 = x1[c + 1]
        p12 = x1[c + 2]
        p13 = x1[c + 3]
        p20 = x2[c]
        p21 = x2[c + 1]
        p22 = x2[c + 2]
        p23 = x2[c + 3]
        p30 = x3[c]
        p31 = x3[c + 1]
        p32 = x3[c + 2]
        p33 = x3[c + 3]
        l0 = lt[c]
        l1 = lt[c + 1]
        l2 = lt[c + 2]
        l3 = lt[c + 3]
        if c == 0:
            for u in range(n_u):
                q0 = l0[u]
                q1 = l1[u]
                q2 = l2[u]
                q3 = l3[u]
                b0[u] = (p00 * q0 + p01 * q1) + (p02 * q2 + p03 * q3)
                b1[u] = (p10 * q0 + p11 * q1) + (p12 * q2 + p13 * q3)
                b2[u] = (p20 * q0 + p21 * q1) + (p22 * q2 + p23 * q3)
                b3[u] = (p30 * q0 + p31 * q1) + (p32 * q2 + p33 * q3)
        else:
            for u in range(n_u):
                q0 = l0[u]
                q1 = l1[u]
                q2 = l2[u]
                q3 = l3[u]
                b0[u] += (p00 * q0 + p01 * q1) + (p02 * q2 + p03 * q3)
                b1[u] += (p10 * q0 + p11 * q1) + (p12 * q2 + p13 * q3)
                b2[u] += (p20 * q0 + p21 * q1) + (p22 * q2 + p23 * q3)
                b3[u] += (p30 * q0 + p31 * q1) + (p32 * q2 + p33 * q3)
    for c in range(n4, dp):
        p0 = x0[c]
        p1 = x1[c]
        p2 = x2[c]
        p3 = x3[c]
        l0 = lt[c]
        for u in range(n_u):
            q0 = l0[u]
            b0[u] += p0 * q0
            b1[u] += p1 * q0
            b2[u] += p2 * q0
            b3[u] += p3 * q0


@njit(fastmath=_FM, cache=True, boundscheck=False)
def _row_max(row, mv):
    """``max(row)`` with 8 independent running maxima (kept in ``mv``).

    A plain ``m = max(m, row[u])`` loop is one serial dependency chain
    (numba does not mark the select as NaN-free, so LLVM does not vectorise
    it); eight interleaved chains run about 5x faster.
    """
    n_u = row.shape[0]
    if n_u < 16:
        m = row[0]
        for u in range(1, n_u):
            v = row[u]
            m = v if v > m else m
        return m
    for j in range(8):
        mv[j] = row[j]
    n8 = n_u // 8
    for b in range(1, n8):
        base = b * 8
        for j in range(8):
            v = row[base + j]
            mv[j] = v if v > mv[j] else mv[j]
    for u in range(n8 * 8, n_u):
        v = row[u]
        mv[0] = v if v > mv[0] else mv[0]
    m = mv[0]
    for j in range(1, 8):
        m = mv[j] if mv[j] > m else m
    return m


@njit(fastmath=_FM, cache=True, boundscheck=False)
def _row_lse(row, w, mv):
    """In place: ``row[u] <- exp(row[u] - m)``; returns ``(m, s)`` with
    ``m = max_u row[u]`` and ``s = sum_u w[u] exp(row[u] - m)``."""
    n_u = row.shape[0]
    m = _row_max(row, mv)
    s = 0.0
    for u in range(n_u):
        e = exp_nonpos(row[u] - m)
        row[u] = e
        s += w[u] * e
    return m, s


@njit(fastmath=_FM, cache=True, boundscheck=False)
def _block(x, lt, w, own, n_rows, bsize, blk, buf, mv, g, rpart):
    i0 = blk * bsize
    i1 = min(n_rows, i0 + bsize)
    n_u = lt.shape[1]
    for iq in range(i0, i1, 4):
        _products4(x, iq, lt, buf)
        inv0 = 0.0
        inv1 = 0.0
        inv2 = 0.0
        inv3 = 0.0
        for r in range(4):
            i = iq + r
            if i < i1:
                row = buf[r]
                a_own = row[own[i]]
                m, s = _row_lse(row, w, mv)
                g[i] = (a_own - m) - np.log(s)
                inv = 1.0 / s
            else:  # padding row: contributes nothing to r_u
                inv = 0.0
            if r == 0:
                inv0 = inv
            elif r == 1:
                inv1 = inv
            elif r == 2:
                inv2 = inv
            else:
                inv3 = inv
        e0 = buf[0]
        e1 = buf[1]
        e2 = buf[2]
        e3 = buf[3]
        for u in range(n_u):
            rpart[u] += (e0[u] * inv0 + e1[u] * inv1) + (e2[u] * inv2 + e3[u] * inv3)


@njit(fastmath=_FM, cache=True, parallel=True)
def ig_terms(x, lt, w, own, n_rows, bsize):
    """Per-observation terms of the information-gain estimator.

    Parameters
    ----------
    x : ndarray of float64, shape (K4, D)
        Simulated count vectors (all modalities concatenated), C-contiguous,
        rows padded with zeros to a multiple of 4 (``K4 >= n_rows``).
    lt : ndarray of float64, shape (D, U)
        ``lt[x, u] = log p_u[x]`` (``LOG_ZERO`` for zero probabilities),
        C-contiguous.
    w : ndarray of float64, shape (U,)
        Weight of each distinct row in the inner mean (multiplicity / K).
    own : ndarray of int64, shape (n_rows,)
        Distinct row that generated each observation.
    n_rows : int
        K, the number of observations.
    bsize : int
        Rows per block, a multiple of 4 (:func:`block_rows`).

    Returns
    -------
    g : ndarray, shape (K,)
        ``g_i = a[i, own_i] - log sum_u w_u exp(a[i, u])``.
    rpart : ndarray, shape (n_blocks, U)
        Per-block partial sums of ``exp(a[i, u]) / D_i``; summing the rows in
        order and dividing by K gives ``r_u``.
    """
    n_u = lt.shape[1]
    n_blocks = (n_rows + bsize - 1) // bsize
    g = np.empty(n_rows)
    rpart = np.zeros((n_blocks, n_u))
    for blk in prange(n_blocks):
        buf = np.empty((4, n_u))
        mv = np.empty(8)
        _block(x, lt, w, own, n_rows, bsize, blk, buf, mv, g, rpart[blk])
    return g, rpart


@njit(fastmath=_FM, cache=True)
def ig_terms_serial(x, lt, w, own, n_rows, bsize):
    """:func:`ig_terms` on one thread (same blocks, same bits)."""
    n_u = lt.shape[1]
    n_blocks = (n_rows + bsize - 1) // bsize
    g = np.empty(n_rows)
    rpart = np.zeros((n_blocks, n_u))
    buf = np.empty((4, n_u))
    mv = np.empty(8)
    for blk in range(n_blocks):
        _block(x, lt, w, own, n_rows, bsize, blk, buf, mv, g, rpart[blk])
    return g, rpart


def block_rows(n_rows: int) -> int:
    """Rows per block for K = ``n_rows``: 64, or more (a multiple of 4) so that
    there are at most ``MAX_BLOCKS`` blocks. Depends on K only."""
    per = -(-n_rows // MAX_BLOCKS)
    return max(BLOCK_ROWS, -(-per // 4) * 4)


def compute_terms(x, lt, w, own, n_rows):
    """``(g, r)`` of the estimator: :func:`ig_terms` or, for small problems,
    :func:`ig_terms_serial`; ``r`` is the block partial sums added in block
    order and divided by K (independent of the thread count)."""
    work = n_rows * lt.shape[0] * lt.shape[1]
    kern = ig_terms if work >= PARALLEL_MIN_WORK else ig_terms_serial
    g, rpart = kern(x, lt, w, own, n_rows, block_rows(n_rows))
    return g, rpart.sum(axis=0) / n_rows
