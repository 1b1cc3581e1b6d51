"""Compiled kernels of the MHDP collapsed Gibbs sampler (Chinese restaurant franchise).

Private module: :class:`mhdp.model.MHDP` owns the state arrays and calls these
workers. Every kernel is single-threaded per chain and seeds its generator at
entry, so a seed gives the same chain bit for bit: the training kernels use a
xoshiro256+ generator of their own (``_rand``, several times cheaper per draw
than numba's ``np.random``); the parallel recognition kernel draws from
numba's generator, seeded per object's chain.

State layout (training)
-----------------------
Tokens (features) are stored per object, contiguously: object ``j`` owns
tokens ``obj_start[j]:obj_start[j+1]``. ``tok_bin`` is the global bin index
(``bin_offset[m] + x``), ``bin_mod`` maps a global bin to its modality.
Each object owns as many table *slots* as it has tokens, and its active tables
are kept compact: they are slots ``obj_start[j] : obj_start[j] + n_tables[j]``
(when a table empties, the object's last table moves into its slot and its
tokens are relabelled). Slots past ``n_tables[j]`` have ``table_n == 0`` and
``table_ntok == 0``. ``tok_table`` holds global slot ids. (``slot_perm`` and
``slot_pos`` are not used any more; they stay in the signature.)
Dishes (categories) live in rows of ``dish_bin`` (weighted counts per global
bin) with ``dish_mod`` (weighted totals per modality), ``dish_inv`` (the
reciprocal of ``dish_mod + d_m alpha0_m``, refreshed when the kernel returns)
and ``dish_tables`` (M_k); ``dish_list[:n_dishes[0]]`` lists the active ones,
``dish_free`` the free rows (a stack, popped from ``n_free[0] - 1``), whose
counts are all zero. The kernel renumbers the active dishes to rows
``0 .. n_dishes-1`` at the start of each phase (a relabelling, which leaves the
chain's law unchanged), so loops over "all dishes" run over a short prefix of
rows. ``dish_bin`` and ``dish_mod`` should be Fortran-ordered (rows contiguous
per bin), which makes those loops contiguous; any layout is correct.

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
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# renormalisation of positive normal doubles: mantissa bits, exponent of 1.0
_MANT = (1 << 52) - 1
_EXP_ONE = 1023 << 52
_LN2 = math.log(2.0)
# slack of the upper bound of p_new (the predictives are <= 1 in exact arithmetic)
_P_HI_SLACK = 1.01

# xoshiro256+ (Blackman & Vigna), seeded by splitmix64: the training kernels' generator
_SM1 = np.uint64(0x9E3779B97F4A7C15)
_SM2 = np.uint64(0xBF58476D1CE4E5B9)
_SM3 = np.uint64(0x94D049BB133111EB)
_TWO_M53 = 1.0 / 9007199254740992.0


@njit(cache=True)
def _rng_seed(seed):
    """State (4 x uint64) of the generator for an integer seed."""
    s = np.empty(4, dtype=np.uint64)
    z = np.uint64(seed)
    for i in range(4):
        z = z + _SM1
        x = z
        x = (x ^ (x >> np.uint64(30))) * _SM2
        x = (x ^ (x >> np.uint64(27))) * _SM3
        s[i] = x ^ (x >> np.uint64(31))
    return s


@njit(cache=True)
def _rand(s):
    """Next uniform double in [0, 1) (53 random bits) from state ``s``."""
    s0 = s[0]
    s1 = s[1]
    s2 = s[2]
    s3 = s[3]
    r = s0 + s3
    t = s1 << np.uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = (s3 << np.uint64(45)) | (s3 >> np.uint64(19))
    s[0] = s0
    s[1] = s1
    s[2] = s2
    s[3] = s3
    return float(r >> np.uint64(11)) * _TWO_M53


@njit(cache=True)
def _remove_dish(k, dish_list, dish_pos, n_dishes, dish_free, n_free):
    p = dish_pos[k]
    last = dish_list[n_dishes[0] - 1]
    dish_list[p] = last
    dish_pos[last] = p
    n_dishes[0] -= 1
    dish_free[n_free[0]] = k
    n_free[0] += 1
    dish_pos[k] = -1


@njit(cache=True)
def _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free):
    """Return a free dish row, or -1 when the capacity is exhausted."""
    if n_free[0] == 0:
        return -1
    n_free[0] -= 1
    k = dish_free[n_free[0]]
    dish_list[n_dishes[0]] = k
    dish_pos[k] = n_dishes[0]
    n_dishes[0] += 1
    return k


@njit(cache=True)
def _reset_dish(k, dish_bin, dish_mod, dish_ntok):
    for b in range(dish_bin.shape[1]):
        dish_bin[k, b] = 0.0
    for m in range(dish_mod.shape[1]):
        dish_mod[k, m] = 0.0
    dish_ntok[k] = 0


@njit(cache=True)
def _refresh_inv(dish_mod, dish_inv, dA):
    for m in range(dish_mod.shape[1]):
        for k in range(dish_mod.shape[0]):
            dish_inv[k, m] = 1.0 / (dish_mod[k, m] + dA[m])


@njit(cache=True)
def _compact_dishes(obj_start, table_dish, n_tables, dish_bin, dish_mod, dish_tables, dish_ntok,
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
                dish_ntok[q] = dish_ntok[k]
                dish_tables[k] = 0
                _reset_dish(k, dish_bin, dish_mod, dish_ntok)
        for j in range(obj_start.shape[0] - 1):
            base = obj_start[j]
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


@njit(cache=True)
def _categorical(weights, n, u):
    total = 0.0
    for i in range(n):
        total += weights[i]
    target = u * total
    acc = 0.0
    for i in range(n):
        acc += weights[i]
        if acc > target:
            return i
    # Rounding: return the last positive entry.
    for i in range(n - 1, -1, -1):
        if weights[i] > 0.0:
            return i
    return n - 1



@njit(cache=True)
def gibbs_sweep(
    seed,
    start_token,
    obj_start,
    tok_bin,
    tok_table,
    bin_mod,
    mod_weight,
    alpha0,
    dims,
    lam,
    gamma,
    table_n,
    table_ntok,
    table_dish,
    slot_perm,
    slot_pos,
    n_tables,
    dish_bin,
    dish_mod,
    dish_inv,
    dish_tables,
    dish_ntok,
    dish_list,
    dish_pos,
    n_dishes,
    dish_free,
    n_free,
    total_tables,
    do_tables,
):
    """One sweep of token (table) moves from ``start_token`` on, then table (dish) moves.

    Returns the token index at which it stopped for lack of a free dish row
    (the caller grows the dish arrays and calls again from there), or -1 when
    the sweep is complete. Unassigned tokens (``tok_table == -1``) are seated
    sequentially, which is the initialisation. ``slot_perm`` and ``slot_pos``
    are not used (the tables are kept compact per object).
    """
    rs = _rng_seed(seed)
    n_obj = obj_start.shape[0] - 1
    n_bins = dish_bin.shape[1]
    n_mod = dims.shape[0]
    kcap = dish_bin.shape[0]
    dA = np.empty(n_mod)
    for m in range(n_mod):
        dA[m] = dims[m] * alpha0[m]
    _compact_dishes(obj_start, table_dish, n_tables, dish_bin, dish_mod, dish_tables, dish_ntok,
                    dish_list, dish_pos, n_dishes, dish_free, n_free)
    hw = n_dishes[0]  # rows >= hw are free and zero
    mk = np.zeros(kcap)  # M_k as floats
    for k in range(kcap):
        mk[k] = dish_tables[k]
    maxtok = 0
    for jj in range(n_obj):
        nt = obj_start[jj + 1] - obj_start[jj]
        if nt > maxtok:
            maxtok = nt
    cum = np.empty(maxtok + 1)
    p_hi_m = np.empty(n_mod)
    t_cached = -1
    fk = np.empty(kcap)
    dcum = np.empty(kcap)
    j0 = 0
    while obj_start[j0 + 1] <= start_token:
        j0 += 1
    # ---- token (table) moves ------------------------------------------------
    for j in range(j0, n_obj):
        base = obj_start[j]
        i_lo = base
        if start_token > i_lo:
            i_lo = start_token
        for i in range(i_lo, obj_start[j + 1]):
            b = tok_bin[i]
            m = bin_mod[b]
            w = mod_weight[m]
            a0 = alpha0[m]
            da = dA[m]
            t = tok_table[i]
            if t >= 0 and table_ntok[t] == 1:
                # the token is alone at its table: remove it, and the table (the object's last
                # table takes its slot), and the dish if that was its last table
                k = table_dish[t]
                dish_bin[k, b] -= w
                dish_mod[k, m] -= w
                dish_ntok[k] -= 1
                last = base + n_tables[j] - 1
                if t != last:
                    table_n[t] = table_n[last]
                    table_ntok[t] = table_ntok[last]
                    table_dish[t] = table_dish[last]
                    for ii in range(base, obj_start[j + 1]):
                        if tok_table[ii] == last:
                            tok_table[ii] = t
                table_n[last] = 0.0
                table_ntok[last] = 0
                table_dish[last] = 0
                n_tables[j] -= 1
                dish_tables[k] -= 1
                mk[k] -= 1.0
                total_tables[0] -= 1
                if dish_tables[k] == 0:
                    _remove_dish(k, dish_list, dish_pos, n_dishes, dish_free, n_free)
                    _reset_dish(k, dish_bin, dish_mod, dish_ntok)
                tok_table[i] = -1
                t = -1
            # Otherwise the token stays seated while its table is drawn, and the weights are
            # computed as if it were removed (its table's size and its dish's counts minus w):
            # when it draws its own table again, nothing changes.
            kt = -1
            if t >= 0:
                kt = table_dish[t]
            # weights of the object's tables: table_n * predictive of the feature under its dish
            nt = n_tables[j]
            S = 0.0
            for q in range(nt):
                s = base + q
                kq = table_dish[s]
                sub = w if kq == kt else 0.0
                tn = table_n[s] - (w if s == t else 0.0)
                S += tn * ((dish_bin[kq, b] + a0 - sub) / (dish_mod[kq, m] + da - sub))
                cum[q] = S
            if total_tables[0] != t_cached:
                # bounds of the new-table weight, which depend on T only
                t_cached = total_tables[0]
                T = float(t_cached)
                for mm in range(n_mod):
                    p_hi_m[mm] = _P_HI_SLACK * lam * (T + gamma / dims[mm]) / (T + gamma)
            p_hi = p_hi_m[m]
            mix = 0.0
            fnew = 0.0
            u = _rand(rs)
            target = u * (S + p_hi)
            if target < S:
                # an existing table, certainly (p_new <= p_hi); given that, target is uniform on [0, S)
                existing = True
            else:
                # the exact weight of a new table
                fnew = 1.0 / dims[m]
                mix = 0.0
                for k in range(hw):
                    sub = w if k == kt else 0.0
                    f = (dish_bin[k, b] + a0 - sub) / (dish_mod[k, m] + da - sub)
                    fk[k] = f
                    mix += mk[k] * f
                    dcum[k] = mix
                p_new = lam * (mix + gamma * fnew) / (float(total_tables[0]) + gamma)
                existing = u * (S + p_new) < S
                if existing:
                    target = _rand(rs) * S
            if existing:
                q = 0
                while q < nt - 1 and cum[q] <= target:
                    q += 1
                s = base + q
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
                dish_ntok[kt] -= 1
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
                        _refresh_inv(dish_mod, dish_inv, dA)
                        return i
                    if k >= hw:
                        hw = k + 1
                s = base + n_tables[j]
                n_tables[j] += 1
                table_dish[s] = k
                table_n[s] = 0.0
                table_ntok[s] = 0
                dish_tables[k] += 1
                mk[k] += 1.0
                total_tables[0] += 1
            tok_table[i] = s
            table_n[s] += w
            table_ntok[s] += 1
            dish_bin[k, b] += w
            dish_mod[k, m] += w
            dish_ntok[k] += 1

    if not do_tables:
        _refresh_inv(dish_mod, dish_inv, dA)
        return -1
    # ---- table (dish) moves -------------------------------------------------
    _compact_dishes(obj_start, table_dish, n_tables, dish_bin, dish_mod, dish_tables, dish_ntok,
                    dish_list, dish_pos, n_dishes, dish_free, n_free)
    hw = n_dishes[0]
    for k in range(kcap):
        mk[k] = dish_tables[k]
    # L factors (each in [lmin, cmax]) keep a product started in [1, 2) normal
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
        if ntab == 1:
            for q in range(ntok):
                order[q] = base + q
            cnt[0] = ntok
        else:
            # counting sort of the object's tokens by table (local index)
            for q in range(ntab + 1):
                cnt[q] = 0
            for i in range(base, base + ntok):
                cnt[tok_table[i] - base + 1] += 1
            for q in range(ntab):
                cnt[q + 1] += cnt[q]
            for i in range(base, base + ntok):
                r = tok_table[i] - base
                order[cnt[r]] = i
                cnt[r] += 1
        # cnt[r] is now the end of table r's run; its start is cnt[r] - table_ntok
        for r in range(ntab):
            s = base + r
            end = cnt[r]
            beg = end - table_ntok[s]
            k_old = table_dish[s]
            # group the table's features by bin and by modality (branch-free)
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
                # remove the table from its dish
                dish_bin[k_old, bb] -= c * mod_weight[mm]
            for g in range(nmg):
                mm = gmod[g]
                gmc[g] = mcnt[mm]
                mcnt[mm] = 0
                dish_mod[k_old, mm] -= gmc[g] * mod_weight[mm]
            dish_ntok[k_old] -= table_ntok[s]
            dish_tables[k_old] -= 1
            mk[k_old] -= 1.0
            total_tables[0] -= 1
            dead = dish_tables[k_old] == 0
            if dead:
                _remove_dish(k_old, dish_list, dish_pos, n_dishes, dish_free, n_free)
                _reset_dish(k_old, dish_bin, dish_mod, dish_ntok)
            # likelihood of the table's features under every dish row < hwp (rows >= hw are
            # zero and unused) and under a new dish
            hwp = (hw + 3) // 4 * 4
            if hwp > kcap:
                hwp = kcap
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
            # the new dish: sums of log rising factorials, tabulated per modality
            # (written out here: a helper taking the arrays costs reference counting per call)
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
            # weights M_k * PN/PD * 2^(EN-ED) and gamma * exp(lnew), relative to the largest exponent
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
            dq = _categorical(wts, hwp + 1, _rand(rs))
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
            for g in range(ng):
                bb = gbin[g]
                dish_bin[k_new, bb] += gbc[g] * mod_weight[bin_mod[bb]]
            for g in range(nmg):
                mm = gmod[g]
                dish_mod[k_new, mm] += gmc[g] * mod_weight[mm]
            dish_ntok[k_new] += table_ntok[s]
            dish_tables[k_new] += 1
            mk[k_new] += 1.0
            total_tables[0] += 1
    _refresh_inv(dish_mod, dish_inv, dA)
    return -1


@njit(cache=True)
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


@njit(cache=True)
def log_joint(dish_bin, dish_list, n_dishes, dish_tables, bin_mod, mod_weight, alpha0, dims,
              obj_start, n_tables, table_n, n_w, lam, gamma):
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
    for j in range(obj_start.shape[0] - 1):
        base = obj_start[j]
        for s in range(base, base + n_tables[j]):
            ll += math.lgamma(table_n[s])
        ll += n_tables[j] * llam + glam - math.lgamma(lam + n_w[j])
    return ll


# ---------------------------------------------------------------------------
# Recognition of new objects with the training state fixed
# ---------------------------------------------------------------------------


@njit(cache=True)
def _recognize_chain(
    seed,
    tok_bin,
    bin_mod,
    mod_weight,
    theta,
    log_theta,
    prior,
    lam,
    burn_in,
    n_samples,
    thin,
    out,
):
    """Run one recognition chain for one object; write ``n_samples`` rows of pi into ``out``.

    ``theta`` is (C+1, n_bins): the fixed training emissions, the last row the
    prior predictive of a not-yet-seen category. ``prior`` is (C+1,): the
    training table counts M_k and gamma last. A table's dish is drawn from the
    likelihood of all of its features under the fixed emissions.
    """
    np.random.seed(seed)
    n = tok_bin.shape[0]
    nk = theta.shape[0]
    n_bins = theta.shape[1]
    prior_total = 0.0
    for k in range(nk):
        prior_total += prior[k]
    # predictive of a feature at a new table, fixed because the emissions are fixed
    newtab = np.empty(n_bins)
    for b in range(n_bins):
        acc = 0.0
        for k in range(nk):
            acc += prior[k] * theta[k, b]
        newtab[b] = lam * acc / prior_total
    table_n = np.zeros(n + 1)
    table_ntok = np.zeros(n + 1, dtype=np.int64)
    table_dish = np.zeros(n + 1, dtype=np.int64)
    active = np.empty(n + 1, dtype=np.int64)  # active table ids
    pos = np.full(n + 1, -1, dtype=np.int64)
    free = np.empty(n + 1, dtype=np.int64)
    for q in range(n + 1):
        free[q] = n - q
    n_free = n + 1
    n_act = 0
    tok_table = np.full(n, -1, dtype=np.int64)
    wts = np.empty(n + 2)
    dw = np.empty(nk)
    logp = np.empty(nk)
    total_w = 0.0
    for i in range(n):
        total_w += mod_weight[bin_mod[tok_bin[i]]]
    n_sweeps = burn_in + n_samples * thin
    row = 0
    cnt = np.zeros(n + 2, dtype=np.int64)
    order = np.empty(n, dtype=np.int64)
    for sweep in range(n_sweeps):
        for i in range(n):
            b = tok_bin[i]
            w = mod_weight[bin_mod[b]]
            t = tok_table[i]
            if t >= 0:
                table_n[t] -= w
                table_ntok[t] -= 1
                if table_ntok[t] == 0:
                    table_n[t] = 0.0
                    p = pos[t]
                    last = active[n_act - 1]
                    active[p] = last
                    pos[last] = p
                    pos[t] = -1
                    n_act -= 1
                    free[n_free] = t
                    n_free += 1
            for q in range(n_act):
                s = active[q]
                wts[q] = table_n[s] * theta[table_dish[s], b]
            wts[n_act] = newtab[b]
            c = _categorical(wts, n_act + 1, np.random.random())
            if c < n_act:
                s = active[c]
            else:
                for k in range(nk):
                    dw[k] = prior[k] * theta[k, b]
                kk = _categorical(dw, nk, np.random.random())
                n_free -= 1
                s = free[n_free]
                active[n_act] = s
                pos[s] = n_act
                n_act += 1
                table_dish[s] = kk
                table_n[s] = 0.0
                table_ntok[s] = 0
            tok_table[i] = s
            table_n[s] += w
            table_ntok[s] += 1
        # table moves: counting sort of tokens by table id
        for q in range(n + 2):
            cnt[q] = 0
        for i in range(n):
            cnt[tok_table[i] + 1] += 1
        for q in range(n + 1):
            cnt[q + 1] += cnt[q]
        for i in range(n):
            r = tok_table[i]
            order[cnt[r]] = i
            cnt[r] += 1
        for q in range(n_act):
            s = active[q]
            end = cnt[s]
            beg = end - table_ntok[s]
            best = -np.inf
            for k in range(nk):
                lp = np.log(prior[k])
                for p in range(beg, end):
                    lp += log_theta[k, tok_bin[order[p]]]
                logp[k] = lp
                if lp > best:
                    best = lp
            for k in range(nk):
                dw[k] = np.exp(logp[k] - best)
            table_dish[s] = _categorical(dw, nk, np.random.random())
        if sweep >= burn_in and (sweep - burn_in) % thin == thin - 1:
            for k in range(nk):
                out[row, k] = 0.0
            for q in range(n_act):
                s = active[q]
                out[row, table_dish[s]] += table_n[s]
            for k in range(nk):
                out[row, k] /= total_w
            row += 1


@njit(cache=True, parallel=True)
def recognize_many(
    seeds,
    obj_start,
    tok_bin,
    bin_mod,
    mod_weight,
    theta,
    log_theta,
    prior,
    lam,
    burn_in,
    n_samples,
    thin,
    out,
):
    """Recognition chains for many objects (or chains) in parallel.

    Chain ``c`` uses tokens ``obj_start[c]:obj_start[c+1]`` and writes
    ``out[c]`` of shape (n_samples, C+1). Each chain seeds its own generator,
    so the result does not depend on the number of threads.
    """
    n_chain = obj_start.shape[0] - 1
    for c in prange(n_chain):
        _recognize_chain(
            seeds[c],
            tok_bin[obj_start[c] : obj_start[c + 1]],
            bin_mod,
            mod_weight,
            theta,
            log_theta,
            prior,
            lam,
            burn_in,
            n_samples,
            thin,
            out[c],
        )
