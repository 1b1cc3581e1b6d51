"""The MHDP collapsed Gibbs sampler (Chinese restaurant franchise): its state, its driver and its kernels.

Private module. :class:`TrainState` owns the state arrays and
:meth:`TrainState.sweep` is the one driver of the compiled sweep
:func:`gibbs_sweep`, used by :meth:`mhdp.model.MHDP.fit`, by the tests and by
``bench/bench_sampler.py``. Every kernel is single-threaded, releases the GIL
(so several chains run in threads, :class:`mhdp.model.MHDP` ``n_chains``) and seeds its
generator at entry, so a seed gives the same chain bit for bit: the kernels
use a xoshiro256+ generator of their own (``_rand``, several times cheaper per
draw than numba's ``np.random``), which with the dish-row bookkeeping they
share with :mod:`mhdp._splitmerge` is in :mod:`mhdp._crf`. Recognition of new objects is in
:mod:`mhdp._recognize`.

State layout
------------
Tokens (features) are stored per object, contiguously: object ``j`` owns
tokens ``obj_start[j]:obj_start[j+1]``. ``tok_bin`` is the global bin index
(``bin_offset[m] + x``), ``bin_mod`` maps a global bin to its modality.
Tables live in a pool sized by tables (see :class:`TrainState`): object ``j``
owns slots ``tab_start[j] : tab_start[j] + tab_cap[j]``, and its active tables
are kept compact: they are slots ``tab_start[j] : tab_start[j] + n_tables[j]``
(when a table empties, the object's last table moves into its slot and its
tokens are relabelled). Slots past ``n_tables[j]`` have ``table_n == 0`` and
``table_ntok == 0``. ``tok_table`` holds table numbers within the object
(slot = ``tab_start[j] + tok_table[i]``).
Dishes (categories) live in rows of ``dish_bin`` (weighted counts per global
bin) with ``dish_mod`` (weighted totals per modality) and ``dish_tables``
(M_k); ``dish_list[:n_dishes[0]]`` lists the active ones, ``dish_free`` the
free rows (a stack, popped from ``n_free[0] - 1``), whose counts are all zero.
The kernel renumbers the active dishes to rows ``0 .. n_dishes-1`` at the
start of each phase (a relabelling, which leaves the chain's law unchanged),
so loops over "all dishes" run over a short prefix of rows. ``dish_bin`` and
``dish_mod`` should be Fortran-ordered (rows contiguous per bin), which makes
those loops contiguous; any layout is correct.

Token moves
-----------
A feature's table is drawn in two stages, which is the same distribution: "an
existing table" with probability S / (S + p_new) (S the summed weights
table_n * predictive of the object's tables), then a table in proportion to
its weight; or a new table, then its dish. The new-table weight p_new needs
the predictive under every dish, but it is below the cheap bound
p_hi = lam (T + gamma / d_m) / (T + gamma) (every predictive is at most 1;
1% slack covers rounding), so when u (S + p_hi) < S the first stage is decided
without it -- almost always -- and u (S + p_hi) is then uniform on [0, S) and
picks the table. The feature is not taken off its table first: the weights are
computed as if it were (its table's size and its dish's counts less its
weight), and the state is only touched when it moves. (A feature alone at its
table is removed first, as the table then disappears.)

Table (dish) moves
------------------
The likelihood of a table's features under dish ``k`` is a product of
Dirichlet-multinomial rising factorials: per distinct bin ``b`` with ``c``
features, prod_{r<c} (n_kb + alpha0_m + r w_m); divided, per modality ``m``
with ``c_m`` features, by prod_{r<c_m} (n_km + d_m alpha0_m + r w_m). The
kernel groups the table's features by bin and by modality once, then
multiplies these factors for all dish rows at once (a contiguous loop over
rows), with no division or logarithm in the loop: every ``L`` factors the
products are renormalised, exactly, to a mantissa in [1, 2) and a binary
exponent kept aside, ``L`` chosen so that no product can leave the normal
range in between. The new dish (zero counts) takes sums of logarithms from
per-modality tables. The dish is drawn from M_k * likelihood (gamma for a new
dish), scaled by the largest binary exponent.

The per-token and per-table steps are ``inline="always"`` helpers, so the
compiled loops are the same as one long function's (a helper called per
token that takes arrays would pay reference counting per call).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._crf import _categorical, _new_dish, _rand, _remove_dish, _reset_dish, _rng_seed
from ._splitmerge import split_merge
from ._validation import check_random_state
from .errors import InputError

# renormalisation of positive normal doubles: mantissa bits, exponent of 1.0
_MANT = (1 << 52) - 1
_EXP_ONE = 1023 << 52
_LN2 = math.log(2.0)
# slack of the upper bound of p_new (the predictives are <= 1 in exact arithmetic)
_P_HI_SLACK = 1.01


@njit(cache=True)
def _compact_dishes(tab_start, table_dish, n_tables, dish_bin, dish_mod, dish_tables,
                    dish_list, dish_pos, n_dishes, dish_free, n_free):
    """Renumber the active dishes to rows 0..nd-1 (in their row order); free rows above."""
    nd = n_dishes[0]
    kcap = dish_bin.shape[0]
    rows = np.sort(dish_list[:nd].copy())
    moved = False
    for q in range(nd):
        if rows[q] != q:
            moved = True
            break
    if moved:
        remap = np.empty(kcap, dtype=np.int64)
        for k in range(kcap):
            remap[k] = k
        # rows[q] >= q and increasing: each copy goes to a free (zero) row
        for q in range(nd):
            k = rows[q]
            remap[k] = q
            if k != q:
                for b in range(dish_bin.shape[1]):
                    dish_bin[q, b] = dish_bin[k, b]
                for m in range(dish_mod.shape[1]):
                    dish_mod[q, m] = dish_mod[k, m]
                dish_tables[q] = dish_tables[k]
                dish_tables[k] = 0
                _reset_dish(k, dish_bin, dish_mod)
        for j in range(n_tables.shape[0]):
            base = tab_start[j]
            for s in range(base, base + n_tables[j]):
                table_dish[s] = remap[table_dish[s]]
    for q in range(nd):
        dish_list[q] = q
        dish_pos[q] = q
    for k in range(nd, kcap):
        dish_pos[k] = -1
    n_free[0] = kcap - nd
    for q in range(kcap - nd):
        dish_free[q] = kcap - 1 - q


@njit(inline="always")
def _renorm(P, Pi, E, n):
    """P[k] = mantissa in [1, 2), E[k] += binary exponent (P positive and normal; exact)."""
    for k in range(n):
        bits = Pi[k]
        E[k] += (bits >> 52) - 1023
        Pi[k] = (bits & _MANT) | _EXP_ONE


@njit(inline="always")
def _rising(P, X, col, c, a0, w, hwp, cnt, L, Pi, E):
    """P[k] *= prod_{r<c} (X[k, col] + a0 + r w) for k < hwp.

    ``cnt`` factors have been multiplied into P since its last renormalisation
    (at most ``L`` are allowed); returns the updated count.
    """
    r0 = 0
    while r0 < c:
        nb = c - r0
        if nb > L:
            nb = L
        if nb >= 4:
            nb = 4
        elif nb == 3:
            nb = 2
        if cnt + nb > L:
            _renorm(P, Pi, E, hwp)
            cnt = 0
        a1 = a0 + r0 * w
        if nb == 1:
            for k in range(hwp):
                P[k] *= X[k, col] + a1
        elif nb == 2:
            a2 = a0 + (r0 + 1) * w
            for k in range(hwp):
                x = X[k, col]
                P[k] *= (x + a1) * (x + a2)
        else:
            a2 = a0 + (r0 + 1) * w
            a3 = a0 + (r0 + 2) * w
            a4 = a0 + (r0 + 3) * w
            for k in range(hwp):
                x = X[k, col]
                P[k] *= ((x + a1) * (x + a2)) * ((x + a3) * (x + a4))
        cnt += nb
        r0 += nb
    return cnt


@njit(cache=True)
def _log_rising_big(c, a0, w):
    """sum_{r<c} log(a0 + r w) = c log w + lgamma(a0/w + c) - lgamma(a0/w)."""
    return c * math.log(w) + math.lgamma(a0 / w + c) - math.lgamma(a0 / w)


# ---------------------------------------------------------------------------
# One sweep: token (table) moves, then table (dish) moves
# ---------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def gibbs_sweep(seed, resume, rs, hw_io, start_token, obj_start, tok_bin, tok_table, bin_mod, mod_weight, alpha0,
                dims, lam, gamma, tab_start, tab_cap, pool_used, table_n, table_ntok, table_dish, n_tables, dish_bin,
                dish_mod, dish_tables, dish_list, dish_pos, n_dishes, dish_free, n_free, total_tables, do_tables):
    """One sweep of token (table) moves from ``start_token`` on, then table (dish) moves.

    Returns -1 when the sweep is complete; ``i >= 0`` when it stopped at
    token ``i`` for lack of a free dish row (the caller grows the dish arrays
    and calls again from there with a new seed); ``-(i + 2)`` when it stopped
    at token ``i`` *before touching it* for lack of room in the table pool
    (the caller grows the pool and calls again with ``resume`` true, which
    continues the same chain: the generator state ``rs`` and the dish rows'
    high-water mark ``hw_io[0]`` are kept, the dishes are not renumbered).
    Unassigned tokens (``tok_table == -1``) are seated sequentially, which is
    the initialisation. Called by :meth:`TrainState.sweep` only (which owns
    the arrays).
    """
    if not resume:
        r0 = _rng_seed(seed)
        for q in range(4):
            rs[q] = r0[q]
    n_obj = obj_start.shape[0] - 1
    n_mod = dims.shape[0]
    kcap = dish_bin.shape[0]
    dA = np.empty(n_mod)
    for m in range(n_mod):
        dA[m] = dims[m] * alpha0[m]
    if not resume:
        _compact_dishes(tab_start, table_dish, n_tables, dish_bin, dish_mod, dish_tables,
                        dish_list, dish_pos, n_dishes, dish_free, n_free)
        hw_io[0] = n_dishes[0]
    mk = np.zeros(kcap)  # M_k as floats
    for k in range(kcap):
        mk[k] = dish_tables[k]
    maxtok = 0
    for jj in range(n_obj):
        nt = obj_start[jj + 1] - obj_start[jj]
        if nt > maxtok:
            maxtok = nt
    stop = _token_moves(rs, hw_io, start_token, obj_start, tok_bin, tok_table, bin_mod, mod_weight, alpha0, dA,
                        dims, lam, gamma, tab_start, tab_cap, pool_used, table_n, table_ntok, table_dish, n_tables,
                        dish_bin, dish_mod, dish_tables, mk, dish_list, dish_pos, n_dishes, dish_free, n_free,
                        total_tables, maxtok)
    if stop != -1 or not do_tables:
        return stop
    _table_moves(rs, obj_start, tok_bin, tok_table, bin_mod, mod_weight, alpha0, dA, gamma, tab_start, table_ntok,
                 table_dish, n_tables, dish_bin, dish_mod, dish_tables, mk, dish_list, dish_pos, n_dishes,
                 dish_free, n_free, total_tables, maxtok)
    return -1


# ---- token moves ----------------------------------------------------------


@njit(inline="always")
def _unseat_lone(i, t, b, m, w, j, base, end, tbase, tok_table, table_n, table_ntok, table_dish, n_tables, dish_bin,
                 dish_mod, dish_tables, mk, dish_list, dish_pos, n_dishes, dish_free, n_free, total_tables):
    """Remove token ``i``, alone at its table ``t``, with the table (the object's last table takes its
    slot) and the dish if that was its last table."""
    k = table_dish[t]
    dish_bin[k, b] -= w
    dish_mod[k, m] -= w
    last = tbase + n_tables[j] - 1
    if t != last:
        table_n[t] = table_n[last]
        table_ntok[t] = table_ntok[last]
        table_dish[t] = table_dish[last]
        rl = last - tbase
        rt = t - tbase
        for ii in range(base, end):
            if tok_table[ii] == rl:
                tok_table[ii] = rt
    table_n[last] = 0.0
    table_ntok[last] = 0
    table_dish[last] = 0
    n_tables[j] -= 1
    dish_tables[k] -= 1
    mk[k] -= 1.0
    total_tables[0] -= 1
    if dish_tables[k] == 0:
        _remove_dish(k, dish_list, dish_pos, n_dishes, dish_free, n_free)
        _reset_dish(k, dish_bin, dish_mod)
    tok_table[i] = -1


@njit(inline="always")
def _existing_weights(base, nt, t, kt, b, m, w, a0, da, table_n, table_dish, dish_bin, dish_mod, cum):
    """Cumulative weights ``cum[:nt]`` of the object's tables (table_n x predictive, token ``i`` taken
    off its table ``t`` / dish ``kt``); returns their sum S."""
    S = 0.0
    for q in range(nt):
        s = base + q
        kq = table_dish[s]
        sub = w if kq == kt else 0.0
        tn = table_n[s] - (w if s == t else 0.0)
        S += tn * ((dish_bin[kq, b] + a0 - sub) / (dish_mod[kq, m] + da - sub))
        cum[q] = S
    return S


@njit(inline="always")
def _dish_mixture(hw, kt, b, m, w, a0, da, dish_bin, dish_mod, mk, dcum):
    """Cumulative ``dcum[:hw]`` of M_k x predictive over the dish rows; returns the sum."""
    mix = 0.0
    for k in range(hw):
        sub = w if k == kt else 0.0
        f = (dish_bin[k, b] + a0 - sub) / (dish_mod[k, m] + da - sub)
        mix += mk[k] * f
        dcum[k] = mix
    return mix


@njit(cache=True)
def _token_moves(rs, hw_io, start_token, obj_start, tok_bin, tok_table, bin_mod, mod_weight, alpha0, dA, dims,
                 lam, gamma, tab_start, tab_cap, pool_used, table_n, table_ntok, table_dish, n_tables, dish_bin,
                 dish_mod, dish_tables, mk, dish_list, dish_pos, n_dishes, dish_free, n_free, total_tables, maxtok):
    """The table moves of the tokens from ``start_token`` on (see the module docstring).

    Returns the token at which it stopped for lack of a free dish row, or
    ``-(i + 2)`` for lack of room in the table pool at token ``i`` (untouched;
    ``hw_io[0]`` then holds the high-water mark), else -1.
    """
    n_obj = obj_start.shape[0] - 1
    n_mod = dims.shape[0]
    kcap = dish_bin.shape[0]
    pool = table_n.shape[0]
    hw = hw_io[0]  # rows >= hw are free and zero
    cum = np.empty(maxtok + 1)
    p_hi_m = np.empty(n_mod)
    t_cached = -1
    dcum = np.empty(kcap)
    j0 = 0
    while obj_start[j0 + 1] <= start_token:
        j0 += 1
    for j in range(j0, n_obj):
        base = obj_start[j]
        end = obj_start[j + 1]
        tbase = tab_start[j]
        i_lo = base
        if start_token > i_lo:
            i_lo = start_token
        for i in range(i_lo, end):
            if n_tables[j] == tab_cap[j] and tab_cap[j] < end - base:
                # the object's tables fill its region of the pool: move them to a region twice as
                # large at the end of the pool (a relabelling of slots; the chain is unchanged)
                newcap = 2 * tab_cap[j]
                if newcap > end - base:
                    newcap = end - base
                nb = pool_used[0]
                if nb + newcap > pool:
                    hw_io[0] = hw
                    return -(i + 2)
                for q in range(n_tables[j]):
                    table_n[nb + q] = table_n[tbase + q]
                    table_ntok[nb + q] = table_ntok[tbase + q]
                    table_dish[nb + q] = table_dish[tbase + q]
                    table_n[tbase + q] = 0.0
                    table_ntok[tbase + q] = 0
                    table_dish[tbase + q] = 0
                pool_used[0] = nb + newcap
                tab_start[j] = nb
                tab_cap[j] = newcap
                tbase = nb
            b = tok_bin[i]
            m = bin_mod[b]
            w = mod_weight[m]
            a0 = alpha0[m]
            da = dA[m]
            t = -1
            r_i = tok_table[i]
            if r_i >= 0:
                t = tbase + r_i
            if t >= 0 and table_ntok[t] == 1:
                _unseat_lone(i, t, b, m, w, j, base, end, tbase, tok_table, table_n, table_ntok, table_dish, n_tables,
                             dish_bin, dish_mod, dish_tables, mk, dish_list, dish_pos, n_dishes, dish_free, n_free,
                             total_tables)
                t = -1
            # Otherwise the token stays seated while its table is drawn, and the weights are
            # computed as if it were removed (its table's size and its dish's counts minus w):
            # when it draws its own table again, nothing changes.
            kt = -1
            if t >= 0:
                kt = table_dish[t]
            nt = n_tables[j]
            S = _existing_weights(tbase, nt, t, kt, b, m, w, a0, da, table_n, table_dish, dish_bin, dish_mod, cum)
            if total_tables[0] != t_cached:
                # bounds of the new-table weight, which depend on T only
                t_cached = total_tables[0]
                T = float(t_cached)
                for mm in range(n_mod):
                    p_hi_m[mm] = _P_HI_SLACK * lam * (T + gamma / dims[mm]) / (T + gamma)
            mix = 0.0
            fnew = 0.0
            u = _rand(rs)
            target = u * (S + p_hi_m[m])
            if target < S:
                # an existing table, certainly (p_new <= p_hi); given that, target is uniform on [0, S)
                existing = True
            else:
                # the exact weight of a new table
                fnew = 1.0 / dims[m]
                mix = _dish_mixture(hw, kt, b, m, w, a0, da, dish_bin, dish_mod, mk, dcum)
                p_new = lam * (mix + gamma * fnew) / (float(total_tables[0]) + gamma)
                existing = u * (S + p_new) < S
                if existing:
                    target = _rand(rs) * S
            if existing:
                q = 0
                while q < nt - 1 and cum[q] <= target:
                    q += 1
                s = tbase + q
                if s == t:
                    continue  # back at its own table
                k = table_dish[s]
            else:
                k = -1
            if t >= 0:
                # the token moves: remove it from its table (which keeps other tokens) and dish
                table_n[t] -= w
                table_ntok[t] -= 1
                dish_bin[kt, b] -= w
                dish_mod[kt, m] -= w
                tok_table[i] = -1
            if not existing:
                # a new table: choose its dish
                target = _rand(rs) * (mix + gamma * fnew)
                k = 0
                while k < hw and dcum[k] <= target:
                    k += 1
                if k == hw:
                    k = _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free)
                    if k < 0:
                        return i
                    if k >= hw:
                        hw = k + 1
                s = tbase + n_tables[j]
                n_tables[j] += 1
                table_dish[s] = k
                table_n[s] = 0.0
                table_ntok[s] = 0
                dish_tables[k] += 1
                mk[k] += 1.0
                total_tables[0] += 1
            tok_table[i] = s - tbase
            table_n[s] += w
            table_ntok[s] += 1
            dish_bin[k, b] += w
            dish_mod[k, m] += w
    return -1


# ---- table (dish) moves ---------------------------------------------------


@njit(cache=True)
def _renorm_period(dish_mod, hw, alpha0, dA):
    """L: how many factors (each in [lmin, cmax]) keep a product started in [1, 2) normal."""
    n_mod = dA.shape[0]
    wtot = 0.0
    for m in range(n_mod):
        for k in range(hw):
            wtot += dish_mod[k, m]
    cmax = 1.0
    lmin = np.inf
    for m in range(n_mod):
        if dA[m] > cmax:
            cmax = dA[m]
        if alpha0[m] < lmin:
            lmin = alpha0[m]
        if dA[m] < lmin:
            lmin = dA[m]
    cmax = 1.0 + 1.01 * wtot + 2.0 * cmax
    lmin = 0.5 * lmin
    span = math.log2(cmax)
    if -math.log2(lmin) > span:
        span = -math.log2(lmin)
    if span < 1.0:
        span = 1.0
    L = int(1000.0 / span)
    if L < 1:
        L = 1
    return L


@njit(inline="always")
def _sort_by_table(base, ntok, ntab, tok_table, order, cnt):
    """Counting sort of an object's tokens by (local) table: table r's run ends at ``cnt[r]``."""
    if ntab == 1:
        for q in range(ntok):
            order[q] = base + q
        cnt[0] = ntok
    else:
        for q in range(ntab + 1):
            cnt[q] = 0
        for i in range(base, base + ntok):
            cnt[tok_table[i] + 1] += 1
        for q in range(ntab):
            cnt[q + 1] += cnt[q]
        for i in range(base, base + ntok):
            r = tok_table[i]
            order[cnt[r]] = i
            cnt[r] += 1


@njit(inline="always")
def _group_table(beg, end, order, tok_bin, bin_mod, bcnt, mcnt, gbin, gbc, gmod, gmc):
    """Group a table's features by bin (``gbin``/``gbc``) and modality (``gmod``/``gmc``), branch-free.

    Returns the numbers of distinct bins and modalities.
    """
    ng = 0
    for p in range(beg, end):
        bb = tok_bin[order[p]]
        c = bcnt[bb]
        gbin[ng] = bb
        ng += c == 0
        bcnt[bb] = c + 1
    nmg = 0
    for g in range(ng):
        bb = gbin[g]
        c = bcnt[bb]
        bcnt[bb] = 0
        gbc[g] = c
        mm = bin_mod[bb]
        x = mcnt[mm]
        gmod[nmg] = mm
        nmg += x == 0
        mcnt[mm] = x + c
    for g in range(nmg):
        mm = gmod[g]
        gmc[g] = mcnt[mm]
        mcnt[mm] = 0
    return ng, nmg


@njit(inline="always")
def _move_table_counts(k, sign, ng, nmg, gbin, gbc, gmod, gmc, bin_mod, mod_weight, dish_bin, dish_mod):
    """Add (``sign`` 1) or remove (-1) a grouped table's weighted counts to / from dish row ``k``."""
    for g in range(ng):
        bb = gbin[g]
        dish_bin[k, bb] += sign * (gbc[g] * mod_weight[bin_mod[bb]])
    for g in range(nmg):
        mm = gmod[g]
        dish_mod[k, mm] += sign * (gmc[g] * mod_weight[mm])


@njit(inline="always")
def _table_likelihoods(hwp, ng, nmg, gbin, gbc, gmod, gmc, bin_mod, mod_weight, alpha0, dA, dish_bin, dish_mod,
                       L, PN, PD, PNi, PDi, EN, ED):
    """Rising-factorial products (PN, EN) / (PD, ED) of a grouped table under every dish row < hwp."""
    for k in range(hwp):
        PN[k] = 1.0
        PD[k] = 1.0
        EN[k] = 0
        ED[k] = 0
    cn = 0
    for g in range(ng):
        bb = gbin[g]
        mm = bin_mod[bb]
        cn = _rising(PN, dish_bin, bb, gbc[g], alpha0[mm], mod_weight[mm], hwp, cn, L, PNi, EN)
    _renorm(PN, PNi, EN, hwp)
    cd = 0
    for g in range(nmg):
        mm = gmod[g]
        cd = _rising(PD, dish_mod, mm, gmc[g], dA[mm], mod_weight[mm], hwp, cd, L, PDi, ED)
    _renorm(PD, PDi, ED, hwp)


@njit(inline="always")
def _log_lik_new_dish(ng, nmg, gbin, gbc, gmod, gmc, bin_mod, mod_weight, alpha0, dA, lnum, lden, fnum, fden):
    """Log likelihood of a grouped table under a new dish: sums of log rising factorials,
    tabulated per modality on demand (``lnum``/``lden`` filled up to ``fnum``/``fden``).

    The numerator (per bin, offsets alpha0) and denominator (per modality, offsets d alpha0) loops are a
    deliberate pair written out: a shared helper taking the tables would cost numba reference counting per
    call in the hottest loop of the table moves."""
    ncol = lnum.shape[1]
    lnew = 0.0
    for g in range(ng):
        mm = bin_mod[gbin[g]]
        c = gbc[g]
        if c < ncol:
            f0 = fnum[mm]
            if c >= f0:
                acc = lnum[mm, f0 - 1]
                for r0 in range(f0 - 1, c):
                    acc += math.log(alpha0[mm] + r0 * mod_weight[mm])
                    lnum[mm, r0 + 1] = acc
                fnum[mm] = c + 1
            lnew += lnum[mm, c]
        else:
            lnew += _log_rising_big(c, alpha0[mm], mod_weight[mm])
    for g in range(nmg):
        mm = gmod[g]
        c = gmc[g]
        if c < ncol:
            f0 = fden[mm]
            if c >= f0:
                acc = lden[mm, f0 - 1]
                for r0 in range(f0 - 1, c):
                    acc += math.log(dA[mm] + r0 * mod_weight[mm])
                    lden[mm, r0 + 1] = acc
                fden[mm] = c + 1
            lnew -= lden[mm, c]
        else:
            lnew -= _log_rising_big(c, dA[mm], mod_weight[mm])
    return lnew


@njit(inline="always")
def _draw_dish(rs, hwp, lnew, gamma, mk, PN, PD, EN, ED, wts):
    """Index of the drawn dish row (``hwp`` for a new dish) from M_k PN/PD 2^(EN-ED) and gamma exp(lnew),
    scaled by the largest binary exponent."""
    l2 = lnew / _LN2
    e_new = int(math.floor(l2))
    f_new = math.exp((l2 - e_new) * _LN2)
    emax = e_new
    for k in range(hwp):
        if mk[k] > 0.0:
            e = EN[k] - ED[k]
            if e > emax:
                emax = e
    for k in range(hwp):
        if mk[k] > 0.0:
            wts[k] = math.ldexp(mk[k] * (PN[k] / PD[k]), EN[k] - ED[k] - emax)
        else:
            wts[k] = 0.0
    wts[hwp] = math.ldexp(gamma * f_new, e_new - emax)
    return _categorical(wts, hwp + 1, _rand(rs))


@njit(cache=True)
def _table_moves(rs, obj_start, tok_bin, tok_table, bin_mod, mod_weight, alpha0, dA, gamma, tab_start, table_ntok,
                 table_dish, n_tables, dish_bin, dish_mod, dish_tables, mk, dish_list, dish_pos, n_dishes,
                 dish_free, n_free, total_tables, maxtok):
    """The dish move of every table (see the module docstring)."""
    n_obj = obj_start.shape[0] - 1
    n_bins = dish_bin.shape[1]
    n_mod = dA.shape[0]
    kcap = dish_bin.shape[0]
    _compact_dishes(tab_start, table_dish, n_tables, dish_bin, dish_mod, dish_tables,
                    dish_list, dish_pos, n_dishes, dish_free, n_free)
    hw = n_dishes[0]
    for k in range(kcap):
        mk[k] = dish_tables[k]
    L = _renorm_period(dish_mod, hw, alpha0, dA)
    PN = np.empty(kcap)
    PD = np.empty(kcap)
    PNi = PN.view(np.int64)
    PDi = PD.view(np.int64)
    EN = np.zeros(kcap, dtype=np.int64)
    ED = np.zeros(kcap, dtype=np.int64)
    wts = np.empty(kcap + 1)
    order = np.empty(maxtok, dtype=np.int64)
    cnt = np.zeros(maxtok + 1, dtype=np.int64)
    bcnt = np.zeros(n_bins, dtype=np.int64)
    mcnt = np.zeros(n_mod, dtype=np.int64)
    gbin = np.empty(maxtok + 1, dtype=np.int64)
    gbc = np.empty(maxtok, dtype=np.int64)
    gmod = np.empty(n_mod + 1, dtype=np.int64)
    gmc = np.empty(n_mod, dtype=np.int64)
    # log rising factorials of the new dish (zero counts), per modality, filled on demand
    ncol = maxtok + 1
    if ncol > 1025:
        ncol = 1025
    if ncol * n_mod > 4_000_000 and ncol > 2:
        ncol = max(2, 4_000_000 // n_mod)
    lnum = np.zeros((n_mod, ncol))
    lden = np.zeros((n_mod, ncol))
    fnum = np.ones(n_mod, dtype=np.int64)
    fden = np.ones(n_mod, dtype=np.int64)
    for j in range(n_obj):
        base = obj_start[j]
        ntok = obj_start[j + 1] - base
        ntab = n_tables[j]
        if ntab == 0:
            continue
        _sort_by_table(base, ntok, ntab, tok_table, order, cnt)
        tbase = tab_start[j]
        for r in range(ntab):
            s = tbase + r
            end = cnt[r]
            k_old = table_dish[s]
            ng, nmg = _group_table(end - table_ntok[s], end, order, tok_bin, bin_mod, bcnt, mcnt, gbin, gbc,
                                   gmod, gmc)
            # remove the table from its dish
            _move_table_counts(k_old, -1.0, ng, nmg, gbin, gbc, gmod, gmc, bin_mod, mod_weight, dish_bin, dish_mod)
            dish_tables[k_old] -= 1
            mk[k_old] -= 1.0
            total_tables[0] -= 1
            dead = dish_tables[k_old] == 0
            if dead:
                _remove_dish(k_old, dish_list, dish_pos, n_dishes, dish_free, n_free)
                _reset_dish(k_old, dish_bin, dish_mod)
            # likelihood of the table's features under every dish row < hwp (rows >= hw are
            # zero and unused) and under a new dish
            hwp = (hw + 3) // 4 * 4
            if hwp > kcap:
                hwp = kcap
            _table_likelihoods(hwp, ng, nmg, gbin, gbc, gmod, gmc, bin_mod, mod_weight, alpha0, dA, dish_bin,
                               dish_mod, L, PN, PD, PNi, PDi, EN, ED)
            lnew = _log_lik_new_dish(ng, nmg, gbin, gbc, gmod, gmc, bin_mod, mod_weight, alpha0, dA, lnum, lden,
                                     fnum, fden)
            dq = _draw_dish(rs, hwp, lnew, gamma, mk, PN, PD, EN, ED, wts)
            if dq < hwp:
                k_new = dq
            else:
                k_new = _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free)
                if k_new < 0:
                    # No room: keep the table where it was (restore a dead dish row).
                    k_new = k_old
                    if dead:
                        # the row was just freed, so it can be taken back
                        k_new = _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free)
                if k_new >= hw:
                    hw = k_new + 1
            table_dish[s] = k_new
            _move_table_counts(k_new, 1.0, ng, nmg, gbin, gbc, gmod, gmc, bin_mod, mod_weight, dish_bin, dish_mod)
            dish_tables[k_new] += 1
            mk[k_new] += 1.0
            total_tables[0] += 1


@njit(cache=True, nogil=True)
def fill_tokens(seed, counts, offset, obj_start, fill, tok_bin):
    """Append one modality's features (bins ``offset + x``, ``counts`` (J, d)) to every object's tokens.

    ``fill[j]`` is the next free position of object j. Insertion is the
    inside-out Fisher-Yates shuffle, so after all modalities each object's
    tokens are in a uniformly random order (up to the 2^-53 resolution of
    the uniforms); seeded.
    """
    rs = _rng_seed(seed)
    for j in range(counts.shape[0]):
        lo = obj_start[j]
        pos = fill[j]
        for x in range(counts.shape[1]):
            c = counts[j, x]
            for _ in range(c):
                r = lo + int(_rand(rs) * (pos - lo + 1))
                tok_bin[pos] = tok_bin[r]
                tok_bin[r] = offset + x
                pos += 1
        fill[j] = pos


@njit(cache=True, nogil=True)
def _obj_mod_counts(obj_start, tok_bin, bin_mod, n_mod):
    """Tokens per object and modality, (J, n_mod) int64."""
    J = obj_start.shape[0] - 1
    out = np.zeros((J, n_mod), dtype=np.int64)
    for j in range(J):
        for i in range(obj_start[j], obj_start[j + 1]):
            out[j, bin_mod[tok_bin[i]]] += 1
    return out


@njit(cache=True, nogil=True)
def log_joint(dish_bin, dish_list, n_dishes, dish_tables, bin_mod, mod_weight, alpha0, dims,
              tab_start, n_tables, table_n, n_w, lam, gamma):
    """Log joint of the features, the seating and the dishes (see ``MHDP.log_likelihood_``).

    Features given the dishes: a Dirichlet-multinomial per dish and modality, in
    unweighted counts (``dish_bin / w``); tables given lambda and dishes given
    gamma: the Chinese restaurant process probabilities, in weighted counts.
    """
    n_bins = dish_bin.shape[1]
    n_mod = dims.shape[0]
    nd = n_dishes[0]
    a_m = np.empty(n_mod)
    const = 0.0  # per dish: sum_b -lgamma(a_b) + sum_m lgamma(a_m)
    for m in range(n_mod):
        a_m[m] = dims[m] * alpha0[m] / mod_weight[m]
        const += math.lgamma(a_m[m])
    a_b = np.empty(n_bins)
    for b in range(n_bins):
        m = bin_mod[b]
        a_b[b] = alpha0[m] / mod_weight[m]
        const -= math.lgamma(a_b[b])
    nm = np.empty(n_mod)
    ll = nd * const
    T = 0.0
    for q in range(nd):
        k = dish_list[q]
        for m in range(n_mod):
            nm[m] = 0.0
        for b in range(n_bins):
            m = bin_mod[b]
            x = dish_bin[k, b] / mod_weight[m]
            if x < 0.0:
                x = 0.0
            nm[m] += x
            if x > 0.0:
                ll += math.lgamma(x + a_b[b])
            else:
                ll += math.lgamma(a_b[b])
        for m in range(n_mod):
            ll -= math.lgamma(nm[m] + a_m[m])
        mt = float(dish_tables[k])
        T += mt
        ll += math.lgamma(mt)
    ll += nd * math.log(gamma) + math.lgamma(gamma) - math.lgamma(gamma + T)
    # tables given lambda (weighted counts); the active tables are compact per object
    llam = math.log(lam)
    glam = math.lgamma(lam)
    for j in range(n_tables.shape[0]):
        base = tab_start[j]
        for s in range(base, base + n_tables[j]):
            ll += math.lgamma(table_n[s])
        ll += n_tables[j] * llam + glam - math.lgamma(lam + n_w[j])
    return ll


# ---------------------------------------------------------------------------
# The training state and its driver
# ---------------------------------------------------------------------------

_U32 = 2**32 - 1


class TrainState:
    """The training sampler's state: the tokens, their tables and the tables' dishes.

    Every array the kernels read or write is an attribute of this object, and
    :meth:`sweep` is the one driver of :func:`gibbs_sweep` (used by
    :meth:`mhdp.model.MHDP.fit`, the tests and ``bench/bench_sampler.py``).

    Memory: the per-token arrays are ``tok_bin`` and ``tok_table`` in the
    narrowest dtypes the data allows (uint8 / uint16 / int32 bins by the
    number of bins; int16 / int32 table numbers by the most tokens of one
    object, which bounds its tables), 3 bytes per token on the synthetic
    recipe. The tables live in a *pool* sized by tables, not tokens: object
    ``j`` owns ``tab_cap[j]`` slots from ``tab_start[j]``; when its tables fill
    them the kernel moves them to a region twice as large at the end of the
    pool (``pool_used``), and when the pool is full it stops before the token
    and :meth:`sweep` grows the pool and resumes the same chain. Between
    sweeps the pool is repacked when more than half of it is unused.

    Parameters
    ----------
    obj_start : array of int, shape (J+1,)
        Object ``j`` owns tokens ``obj_start[j]:obj_start[j+1]`` (each object at least one).
    tok_bin : array of int, shape (n_tokens,)
        Global bin of each token (``bin_offset[m] + x``), in the order the sampler visits them.
    dims : array of int, shape (M,)
        Bins per modality; global bins ``0 .. sum(dims)-1`` are laid out modality after modality.
    weights, alpha0 : array of float, shape (M,)
        The modality weights w^m and Dirichlet parameters alpha0^m.
    kcap : int, default=32
        Initial number of dish rows (grown by doubling as needed).
    obj_mod_counts : array of int, shape (J, M), optional
        Tokens per object and modality (computed from the tokens when not given).

    Attributes
    ----------
    tok_table : int16 or int32 (n_tokens,)
        Table of each token, numbered within its object (-1 before the first sweep).
    tab_start, tab_cap : int64 (J,)
        Object ``j``'s region of the table pool; its tables are slots
        ``tab_start[j] : tab_start[j] + n_tables[j]`` (compact), the rest of
        the region is zero.
    table_n, table_ntok, table_dish : (pool,)
        Per slot: weighted size (float64), number of tokens, dish row (int32).
    pool_used : int64 (1,)
        Slots of the pool handed out to objects.
    n_tables : int64 (J,)
    dish_bin, dish_mod : float64 (kcap, D) / (kcap, M), Fortran-ordered
        Weighted counts per dish row and global bin / modality.
    dish_tables : int64 (kcap,)
        M_k, the tables per dish row.
    dish_list, dish_pos, n_dishes, dish_free, n_free
        The active dish rows ``dish_list[:n_dishes[0]]`` and the free-row stack.
    total_tables : int64 (1,)
    n_w : float64 (J,)
        Weighted number of features per object.
    """

    #: Most tokens the kernels address.
    MAX_TOKENS = 2**31 - 1
    #: Initial table slots per object (at most its tokens).
    INITIAL_TABLES = 4

    @classmethod
    def check_size(cls, n_tok):
        """Refuse more tokens than the kernels can address."""
        if n_tok > cls.MAX_TOKENS:
            raise InputError(f"{n_tok} features in total; the sampler supports at most {cls.MAX_TOKENS}")

    @staticmethod
    def bin_dtype(n_bins):
        """Narrowest dtype of the global bin numbers."""
        return np.uint8 if n_bins <= 2**8 else np.uint16 if n_bins <= 2**16 else np.int32

    @staticmethod
    def table_dtype(max_tokens):
        """Narrowest dtype of the per-object table numbers (and table sizes), given the most tokens of an object."""
        return np.int16 if max_tokens < 2**15 else np.int32

    def __init__(self, obj_start, tok_bin, dims, weights, alpha0, kcap=32, obj_mod_counts=None):
        self.obj_start = np.ascontiguousarray(obj_start, dtype=np.int64)
        n_tok = int(self.obj_start[-1])
        self.check_size(n_tok)
        self.dims = np.ascontiguousarray(dims, dtype=np.int64)
        self.D = int(self.dims.sum())
        self.tok_bin = np.ascontiguousarray(tok_bin, dtype=self.bin_dtype(self.D))
        self.weights = np.ascontiguousarray(weights, dtype=np.float64)
        self.alpha0 = np.ascontiguousarray(alpha0, dtype=np.float64)
        self.bin_mod = np.repeat(np.arange(self.dims.shape[0]), self.dims).astype(np.int64)
        J = self.obj_start.shape[0] - 1
        self.n_mod = int(self.dims.shape[0])
        # weighted features per object, summed modality after modality (as the counts would be)
        if obj_mod_counts is None:
            obj_mod_counts = _obj_mod_counts(self.obj_start, self.tok_bin, self.bin_mod, self.n_mod)
        self.n_w = np.zeros(J)
        for m in range(self.n_mod):
            self.n_w += self.weights[m] * obj_mod_counts[:, m]
        ntok = np.diff(self.obj_start)
        self.max_obj_tokens = int(ntok.max()) if J else 0
        tdt = self.table_dtype(self.max_obj_tokens)
        # written here (np.full, not calloc'd lazy zero pages): page faults taken inside the
        # sampler's first sweep cost more than a sequential fill
        self.tok_table = np.full(n_tok, -1, dtype=tdt)
        self.n_tables = np.zeros(J, dtype=np.int64)
        self.total_tables = np.zeros(1, dtype=np.int64)
        self.n_dishes = np.zeros(1, dtype=np.int64)
        self.n_free = np.zeros(1, dtype=np.int64)
        self.rs = np.zeros(4, dtype=np.uint64)
        self.hw_io = np.zeros(1, dtype=np.int64)
        self._repack(np.minimum(ntok, self.INITIAL_TABLES))
        self._alloc(kcap)

    @classmethod
    def from_counts(cls, counts, weights, alpha0, rng, kcap=32):
        """The state of histograms ``counts`` (one (J, d_m) int array per modality), unseated.

        Each object's tokens are put in a uniformly random order (seeds drawn
        from ``rng``: one per block of 4096 objects and modality); every
        object must have at least one feature.
        """
        counts = [np.ascontiguousarray(c, dtype=np.int64) for c in counts]
        dims = np.array([c.shape[1] for c in counts], dtype=np.int64)
        bin_offset = np.concatenate([[0], np.cumsum(dims)]).astype(np.int64)
        J = counts[0].shape[0]
        per_mod = np.empty((J, len(counts)), dtype=np.int64)
        for mi, c in enumerate(counts):
            per_mod[:, mi] = c.sum(axis=1)
        tot = per_mod.sum(axis=1)
        obj_start = np.concatenate([[0], np.cumsum(tot)]).astype(np.int64)
        cls.check_size(int(obj_start[-1]))
        tok_bin = np.empty(int(obj_start[-1]), dtype=cls.bin_dtype(int(dims.sum())))
        fill = obj_start[:-1].copy()
        for j0 in range(0, J, 4096):  # blocks of objects, so their tokens stay in cache across modalities
            j1 = min(J, j0 + 4096)
            for mi, c in enumerate(counts):
                fill_tokens(int(rng.integers(0, _U32)), c[j0:j1], int(bin_offset[mi]),
                            obj_start[j0 : j1 + 1], fill[j0:j1], tok_bin)
        return cls(obj_start, tok_bin, dims, weights, alpha0, kcap=kcap, obj_mod_counts=per_mod)

    # ------------------------------------------------------------ the table pool
    def _repack(self, caps, size=None):
        """Lay the table pool out afresh: object ``j`` gets ``caps[j]`` slots (>= its tables), in object
        order, in a pool of ``size`` slots (default: the caps' sum plus a quarter); the tables keep their
        numbers within their objects."""
        caps = np.asarray(caps, dtype=np.int64)
        start = np.zeros(caps.shape[0], dtype=np.int64)
        np.cumsum(caps[:-1], out=start[1:])
        used = int(caps.sum())
        if size is None:
            size = used + used // 4 + 16
        tdt = self.tok_table.dtype
        table_n = np.zeros(size)
        table_ntok = np.zeros(size, dtype=tdt)
        table_dish = np.zeros(size, dtype=np.int32)
        nt = self.n_tables
        T = int(nt.sum())
        if T:
            obj = np.repeat(np.arange(nt.shape[0]), nt)
            within = np.arange(T, dtype=np.int64) - np.repeat(np.cumsum(nt) - nt, nt)
            src = self.tab_start[obj] + within
            dst = start[obj] + within
            del obj, within
            table_n[dst] = self.table_n[src]
            table_ntok[dst] = self.table_ntok[src]
            table_dish[dst] = self.table_dish[src]
        self.tab_start, self.tab_cap = start, caps.copy()
        self.table_n, self.table_ntok, self.table_dish = table_n, table_ntok, table_dish
        self.pool_used = np.array([used], dtype=np.int64)

    def _grow_pool(self):
        """More room at the end of the pool (called when the kernel ran out of it): repacked, the
        regions kept, the pool twice their total."""
        caps = self.tab_cap
        used = int(caps.sum())
        self._repack(caps, size=2 * used + 4 * int(caps.max()) + 16)

    def _shrink_pool(self):
        """Between sweeps: repack when more than half the pool is not needed (regions of 2 x tables, >= 4)."""
        ntok = np.diff(self.obj_start)
        want = np.minimum(ntok, np.maximum(2 * self.n_tables, self.INITIAL_TABLES))
        if self.table_n.shape[0] > 2 * int(want.sum()) + 1024:
            self._repack(np.maximum(want, self.n_tables))

    _DISH_ARRAYS = ("dish_bin", "dish_mod", "dish_tables", "dish_list", "dish_pos", "dish_free")

    def _alloc(self, kcap, old=None):
        dish_bin = np.zeros((kcap, self.D), order="F")
        dish_mod = np.zeros((kcap, self.n_mod), order="F")
        dish_tables = np.zeros(kcap, dtype=np.int64)
        dish_list = np.zeros(kcap, dtype=np.int64)
        dish_pos = np.full(kcap, -1, dtype=np.int64)
        if old is None:
            dish_free = np.arange(kcap - 1, -1, -1, dtype=np.int64)
            self.n_free[0] = kcap
        else:
            k0 = old["dish_bin"].shape[0]
            dish_bin[:k0] = old["dish_bin"]
            dish_mod[:k0] = old["dish_mod"]
            dish_tables[:k0] = old["dish_tables"]
            dish_list[:k0] = old["dish_list"]
            dish_pos[:k0] = old["dish_pos"]
            nf = int(self.n_free[0])
            newfree = np.arange(kcap - 1, k0 - 1, -1, dtype=np.int64)
            dish_free = np.concatenate([newfree, old["dish_free"][:nf]])
            dish_free = np.concatenate([dish_free, np.zeros(kcap - dish_free.shape[0], dtype=np.int64)])
            self.n_free[0] = nf + newfree.shape[0]
        self.dish_bin, self.dish_mod, self.dish_tables = dish_bin, dish_mod, dish_tables
        self.dish_list, self.dish_pos, self.dish_free = dish_list, dish_pos, dish_free

    def grow(self):
        """Double the dish rows."""
        self._alloc(2 * self.dish_bin.shape[0], {k: getattr(self, k) for k in self._DISH_ARRAYS})

    def ensure_capacity(self):
        """Keep free dish rows for the table moves (which cannot grow the arrays)."""
        while self.n_free[0] < int(self.n_dishes[0]) + 8:
            self.grow()

    def copy(self) -> "TrainState":
        """An independent copy (arrays copied in their memory order)."""
        new = object.__new__(type(self))
        for k, v in self.__dict__.items():
            new.__dict__[k] = v.copy(order="K") if isinstance(v, np.ndarray) else v
        return new

    # ------------------------------------------------------------ the driver
    def sweep(self, random_state, lam, gamma, *, do_tables=True, first_token=0, split_merge=0) -> int:
        """One Gibbs sweep: every token's table, then every table's dish, then split-merge proposals.

        Parameters
        ----------
        random_state : None, int or numpy.random.Generator
            A kernel seed is drawn from it (``integers(0, 2**32 - 1)``) for
            every kernel call; a Generator is advanced.
        lam, gamma : float
            The concentrations.
        do_tables : bool, default=True
            Also move the tables' dishes (False: token moves only, for profiling).
        first_token : int, default=0
            Move the tokens from this one on only (the ones before keep their
            tables); for tests of single moves.
        split_merge : int, default=0
            Split-merge proposals on the dishes after the sweep
            (:func:`mhdp._splitmerge.split_merge`; with ``do_tables`` only). Their
            counts accumulate in ``split_merge_stats`` (splits proposed,
            accepted, merges proposed, accepted). With 0 no seed is drawn for
            them, so the chain is the one without the move.

        Returns
        -------
        int
            Number of kernel calls (1, plus one per growth of the dish rows).
        """
        rng = check_random_state(random_state)
        start = int(first_token)
        calls = 0
        resume = False
        seed = 0
        self._shrink_pool()
        while True:
            if not resume:
                # (a resumed call continues the chain: the dish rows must stay as they are)
                self.ensure_capacity()
                seed = int(rng.integers(0, _U32))
            calls += 1
            stop = gibbs_sweep(
                seed, resume, self.rs, self.hw_io, start, self.obj_start, self.tok_bin, self.tok_table, self.bin_mod,
                self.weights, self.alpha0, self.dims, float(lam), float(gamma), self.tab_start, self.tab_cap,
                self.pool_used, self.table_n, self.table_ntok, self.table_dish, self.n_tables, self.dish_bin,
                self.dish_mod, self.dish_tables, self.dish_list, self.dish_pos, self.n_dishes, self.dish_free,
                self.n_free, self.total_tables, bool(do_tables),
            )
            if stop == -1:
                if split_merge and do_tables:
                    self._split_merge(rng, gamma, int(split_merge))
                return calls
            if stop >= 0:  # no free dish row: grow the dish arrays, go on with a new seed
                self.grow()
                start, resume = stop, False
            else:  # no room in the table pool: grow it, resume the same chain
                self._grow_pool()
                start, resume = -stop - 2, True

    def _split_merge(self, rng, gamma, n_prop):
        self.ensure_capacity()
        if not hasattr(self, "split_merge_stats"):
            self.split_merge_stats = np.zeros(4, dtype=np.int64)
        split_merge(int(rng.integers(0, _U32)), n_prop, self.obj_start, self.tok_bin, self.tok_table, self.bin_mod,
                    self.weights, self.alpha0, self.dims, float(gamma), self.tab_start, self.n_tables,
                    self.table_ntok, self.table_dish, self.dish_bin, self.dish_mod, self.dish_tables,
                    self.dish_list, self.dish_pos, self.n_dishes, self.dish_free, self.n_free, self.split_merge_stats)

    def log_joint(self, lam, gamma) -> float:
        """Log joint of the features, the seating and the dishes (see ``MHDP.log_joint_``)."""
        return log_joint(self.dish_bin, self.dish_list, self.n_dishes, self.dish_tables, self.bin_mod,
                         self.weights, self.alpha0, self.dims, self.tab_start, self.n_tables, self.table_n,
                         self.n_w, float(lam), float(gamma))

    def resample_concentrations(self, rng, lam, gamma, a, b, n_rounds=5):
        """:func:`resample_concentrations` given this state's tables and dishes."""
        return resample_concentrations(rng, lam, gamma, self.n_w, self.n_tables, int(self.n_dishes[0]), a, b,
                                       n_rounds=n_rounds)

    # --------------------------------------------------------------- reading
    @property
    def n_categories(self) -> int:
        """Number of active dishes."""
        return int(self.n_dishes[0])

    def token_table(self) -> np.ndarray:
        """Global pool slot of every token's table (int64; -1 where unseated)."""
        tok_obj = np.repeat(np.arange(self.n_tables.shape[0]), np.diff(self.obj_start))
        r = self.tok_table.astype(np.int64)
        return np.where(r >= 0, self.tab_start[tok_obj] + r, -1)

    def token_dish(self) -> np.ndarray:
        """Dish row of every token."""
        return self.table_dish[self.token_table()]

    def categories(self):
        """The final state, categories compacted and ordered.

        Returns ``(counts, tables, posterior)``: the (C, D) weighted counts, the
        M_k and the (J, C) P(k | X_j), the categories ordered by the first
        object for which each is the argmax.
        """
        J = self.obj_start.shape[0] - 1
        active = np.sort(self.dish_list[: self.n_dishes[0]])
        nt = self.n_tables
        T = int(nt.sum())
        slot_obj = np.repeat(np.arange(J), nt)
        slots = self.tab_start[slot_obj] + (np.arange(T, dtype=np.int64) - np.repeat(np.cumsum(nt) - nt, nt))
        col = np.full(self.dish_bin.shape[0], -1, dtype=np.int64)
        col[active] = np.arange(active.shape[0])
        post = np.zeros((J, active.shape[0]))
        np.add.at(post, (slot_obj, col[self.table_dish[slots]]), self.table_n[slots])
        post = post / self.n_w[:, None]
        am = np.argmax(post, axis=1)
        first = np.full(active.shape[0], J + np.arange(active.shape[0]))
        for j in range(J - 1, -1, -1):
            first[am[j]] = j
        order = np.argsort(first, kind="stable")
        active = active[order]
        return self.dish_bin[active].copy(), self.dish_tables[active].astype(np.int64), post[:, order]


def resample_concentrations(rng, lam, gamma, n_w, n_tables, n_dishes, a, b, n_rounds=5):
    """Auxiliary-variable updates of lambda and gamma (Escobar & West 1995; Teh et al. 2006).

    ``n_rounds`` alternating updates given the seating: gamma from the
    top-level process with T = ``n_tables.sum()`` tables and K = ``n_dishes``
    dishes, whose conditional is proportional to
    Gamma(gamma; a, b) gamma^K Gamma(gamma) / Gamma(gamma + T); lambda from the
    J restaurant processes with weighted sizes ``n_w`` and ``n_tables``
    tables, proportional to Gamma(lam; a, b) lam^T prod_j Gamma(lam) / Gamma(lam + n_j).
    Each round leaves these conditionals invariant. Values are floored at 1e-6.
    """
    T = float(n_tables.sum())
    K = float(n_dishes)
    for _ in range(n_rounds):
        # gamma: the top-level DP with T "customers" (tables) and K dishes
        eta = rng.beta(gamma + 1.0, T)
        rate = b - np.log(eta)
        odds = (a + K - 1.0) / (T * rate)
        shape = a + K if rng.random() < odds / (1.0 + odds) else a + K - 1.0
        gamma = rng.gamma(shape, 1.0 / rate)
        # lambda: J restaurant processes sharing one concentration
        w = rng.beta(lam + 1.0, n_w)
        s = rng.random(n_w.shape[0]) < (n_w / (n_w + lam))
        lam = rng.gamma(a + T - s.sum(), 1.0 / (b - np.log(w).sum()))
    return float(max(lam, 1e-6)), float(max(gamma, 1e-6))
