"""Split-merge moves of the categories (dishes) of the MHDP sampler.

Private module: :meth:`mhdp._gibbs.TrainState.sweep` calls :func:`split_merge`
after each Gibbs sweep when ``MHDP(split_merge=n)`` asks for ``n`` proposals.

Why. The Gibbs sweep moves one feature, then one table, at a time. A category
can only be split by moving its tables one by one to a new one, and a table
alone in a new category has the prior predictive only: where an object's
features do not repeat within the object (one feature per variable, as in
quantile-binned views), that is never better than a broad existing category,
so the chain stays with two or three categories for ever (measured: ARI 0.08
on the UCI multiple-features digits). Merging two large categories one table
at a time has the opposite problem. A split-merge move changes many tables at
once.

What. The sequentially allocated split-merge of Dahl (2003), on the top level
of the franchise: given the seating (tokens at tables), the tables' dishes are
a Chinese restaurant process with concentration ``gamma`` over the tables,
whose prior is gamma^K prod_k Gamma(M_k) Gamma(gamma) / Gamma(gamma + T), and a
category's likelihood is the product over modalities of the Dirichlet-
multinomial marginal of its pooled histogram. Two tables ``a``, ``b`` are drawn
uniformly. If they share a dish, the dish's other tables are dealt, in random
order, to the group of ``a`` or of ``b`` with probability proportional to the
group's size times the table's predictive under the group; the split is
accepted with probability

    min(1, gamma Gamma(n_A) Gamma(n_B) / Gamma(n_A + n_B) * L(A) L(B) / L(A u B) / q(split)).

If they sit at different dishes, the merge is accepted with the reciprocal
ratio, q being the probability that the same dealing recreates the current two
categories. The move leaves the posterior of the dishes given the seating
invariant (detailed balance, as in Dahl's paper); with one common modality
weight w the likelihoods are the w-scaled Polya urns of the sampler, whose
w^c factors cancel; with weights that differ by modality the sampler has no
joint distribution (see :mod:`mhdp.model`) and this move, like the rest, uses
the same per-feature factors.

All likelihood terms are differences of ``lgamma`` over the bins a table
touches (with ``a_m = alpha0_m / w_m`` the per-bin offset in feature units).
Cost: a merge whose target ratio already rules it out (log u >= -lr, as
log q <= 0) is rejected from the two dish rows alone, before any dealing --
most merges of well-separated categories; the others and every split deal the
tables of the dish(es) involved, each table grouped by bin the first time a
proposal needs it (the objects' tokens are scanned only for those tables).
Measured at 630 objects of the Experiment 2 recipe: 20 proposals take about a
tenth of a Gibbs sweep.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._crf import _new_dish, _rand, _remove_dish, _reset_dish, _rng_seed


@njit(cache=True)
def _table_index(obj_start, tab_start, n_tables):
    """Per active table: its pool slot and its object; per object its first table (the tables numbered 0..T-1)."""
    n_obj = obj_start.shape[0] - 1
    T = 0
    for j in range(n_obj):
        T += n_tables[j]
    slot = np.empty(T, dtype=np.int64)
    tobj = np.empty(T, dtype=np.int64)
    first = np.empty(n_obj + 1, dtype=np.int64)
    t = 0
    for j in range(n_obj):
        first[j] = t
        for r in range(n_tables[j]):
            slot[t] = tab_start[j] + r
            tobj[t] = j
            t += 1
    first[n_obj] = T
    return slot, tobj, first


@njit(inline="always")
def _group_object(j, first, obj_start, tok_bin, tok_table, bin_mod, bcnt, gb, gc, gs, ge, tmod, fill):
    """Group the features of every table of object ``j`` by bin (appended to ``gb``/``gc`` from ``fill[0]``; table
    ``q`` owns ``gs[q]:ge[q]``) and by modality (``tmod[q]``). Tables are grouped on first use only: a sweep's
    proposals touch the tables of a few categories."""
    for q in range(first[j], first[j + 1]):
        r = q - first[j]
        beg = fill[0]
        n = beg
        for i in range(obj_start[j], obj_start[j + 1]):
            if tok_table[i] != r:
                continue
            bb = tok_bin[i]
            if bcnt[bb] == 0:
                gb[n] = bb
                n += 1
            bcnt[bb] += 1
        for g in range(beg, n):
            bb = gb[g]
            gc[g] = bcnt[bb]
            bcnt[bb] = 0
            tmod[q, bin_mod[bb]] += gc[g]
        gs[q] = beg
        ge[q] = n
        fill[0] = n


@njit(inline="always")
def _need(q, tobj, first, obj_start, tok_bin, tok_table, bin_mod, bcnt, gb, gc, gs, ge, tmod, fill):
    if gs[q] < 0:
        _group_object(tobj[q], first, obj_start, tok_bin, tok_table, bin_mod, bcnt, gb, gc, gs, ge, tmod, fill)


@njit(inline="always")
def _pred(q, gs, ge, gb, gc, tmod, bin_mod, a, da, cnt, mcnt):
    """Log predictive of table ``q``'s features given a group's counts ``cnt`` / ``mcnt`` (feature units)."""
    lp = 0.0
    for g in range(gs[q], ge[q]):
        b = gb[g]
        lp += _log_rising(a[bin_mod[b]] + cnt[b], gc[g])
    for m in range(tmod.shape[1]):
        c = tmod[q, m]
        if c > 0:
            lp -= _log_rising(da[m] + mcnt[m], c)
    return lp


@njit(inline="always")
def _log_rising(x, c):
    """log (x (x+1) ... (x+c-1)) (0 for c = 0): the log of a product for small c, else lgamma."""
    if c == 0:
        return 0.0
    if c <= 4:
        p = x
        for r in range(1, c):
            p *= x + r
        return math.log(p)
    return math.lgamma(x + c) - math.lgamma(x)


@njit(inline="always")
def _add(q, gs, ge, gb, gc, tmod, cnt, mcnt, mark, touched, nt):
    """Add table ``q``'s counts to a group; bins seen for the first time are listed in ``touched``.
    Returns the new length of ``touched``."""
    for g in range(gs[q], ge[q]):
        b = gb[g]
        cnt[b] += gc[g]
        if mark[b] == 0:
            mark[b] = 1
            touched[nt] = b
            nt += 1
    for m in range(tmod.shape[1]):
        mcnt[m] += tmod[q, m]
    return nt


@njit(cache=True, nogil=True)
def split_merge(seed, n_prop, obj_start, tok_bin, tok_table, bin_mod, mod_weight, alpha0, dims, gamma, tab_start,
                n_tables, table_ntok, table_dish, dish_bin, dish_mod, dish_tables, dish_list, dish_pos, n_dishes, dish_free,
                n_free, stats):
    """``n_prop`` split-merge proposals on the tables' dishes (see the module docstring).

    Updates the dish arrays in place (the dish rows are left uncompacted: the
    next sweep compacts them). ``stats`` (int64, 4) accumulates the splits
    proposed, splits accepted, merges proposed and merges accepted.
    """
    rs = _rng_seed(seed)
    n_bins = dish_bin.shape[1]
    n_mod = dims.shape[0]
    slot, tobj, first = _table_index(obj_start, tab_start, n_tables)
    T = slot.shape[0]
    if T < 2:
        return
    gs = np.full(T, -1, dtype=np.int64)
    ge = np.full(T, -1, dtype=np.int64)
    tmod = np.zeros((T, n_mod), dtype=np.int64)
    gb = np.empty(obj_start[obj_start.shape[0] - 1], dtype=np.int64)
    gc = np.empty(gb.shape[0], dtype=np.int64)
    bcnt = np.zeros(n_bins, dtype=np.int64)
    fill = np.zeros(1, dtype=np.int64)
    a = np.empty(n_mod)
    da = np.empty(n_mod)
    for m in range(n_mod):
        a[m] = alpha0[m] / mod_weight[m]
        da[m] = dims[m] * alpha0[m] / mod_weight[m]
    cA = np.zeros(n_bins, dtype=np.int64)
    cB = np.zeros(n_bins, dtype=np.int64)
    mA = np.zeros(n_mod, dtype=np.int64)
    mB = np.zeros(n_mod, dtype=np.int64)
    mark = np.zeros(n_bins, dtype=np.int8)
    touched = np.empty(n_bins, dtype=np.int64)
    members = np.empty(T, dtype=np.int64)
    side = np.empty(T, dtype=np.int64)  # 0: a's group, 1: b's group
    log_gamma = math.log(gamma)
    for _p in range(n_prop):
        ia = int(_rand(rs) * T)
        ib = int(_rand(rs) * (T - 1))
        if ib >= ia:
            ib += 1
        ka = table_dish[slot[ia]]
        kb = table_dish[slot[ib]]
        split = ka == kb
        # the other tables of the dish(es) involved, in a uniformly random order
        n = 0
        work = table_ntok[slot[ia]] + table_ntok[slot[ib]]
        for q in range(T):
            if q == ia or q == ib:
                continue
            k = table_dish[slot[q]]
            if k == ka or k == kb:
                members[n] = q
                side[n] = 0 if k == ka else 1
                n += 1
                work += table_ntok[slot[q]]
        u_merge = 0.0
        if not split:
            # A merge is accepted when log u < log q(split) - lr, and log q <= 0: when the target ratio lr of the
            # two categories as they are (their dish rows) already rules it out, reject before dealing. Exact; done
            # when a pass over the bins costs less than the dealing.
            u_merge = math.log(_rand(rs) + 1e-300)
            if n_bins < 2 * work:
                lr0 = log_gamma + math.lgamma(dish_tables[ka]) + math.lgamma(dish_tables[kb]) \
                    - math.lgamma(dish_tables[ka] + dish_tables[kb])
                lr0 += _row_ratio(ka, kb, dish_bin, dish_mod, bin_mod, mod_weight, a, da)
                if u_merge >= -lr0:
                    stats[2] += 1
                    continue
        _need(ia, tobj, first, obj_start, tok_bin, tok_table, bin_mod, bcnt, gb, gc, gs, ge, tmod, fill)
        _need(ib, tobj, first, obj_start, tok_bin, tok_table, bin_mod, bcnt, gb, gc, gs, ge, tmod, fill)
        for i in range(n):
            _need(members[i], tobj, first, obj_start, tok_bin, tok_table, bin_mod, bcnt, gb, gc, gs, ge, tmod, fill)
        for i in range(n - 1, 0, -1):  # Fisher-Yates
            r = int(_rand(rs) * (i + 1))
            members[i], members[r] = members[r], members[i]
            side[i], side[r] = side[r], side[i]
        # deal them: log q of the dealing; log L(A), log L(B) by the chain rule
        lq = 0.0
        lA = _pred(ia, gs, ge, gb, gc, tmod, bin_mod, a, da, cA, mA)
        nt = _add(ia, gs, ge, gb, gc, tmod, cA, mA, mark, touched, 0)
        lB = _pred(ib, gs, ge, gb, gc, tmod, bin_mod, a, da, cB, mB)
        nt = _add(ib, gs, ge, gb, gc, tmod, cB, mB, mark, touched, nt)
        nA = 1
        nB = 1
        for i in range(n):
            q = members[i]
            pa = _pred(q, gs, ge, gb, gc, tmod, bin_mod, a, da, cA, mA)
            pb = _pred(q, gs, ge, gb, gc, tmod, bin_mod, a, da, cB, mB)
            wa = pa + math.log(nA)
            wb = pb + math.log(nB)
            hi = wa if wa > wb else wb
            lse = hi + math.log(math.exp(wa - hi) + math.exp(wb - hi))
            if split:
                side[i] = 0 if _rand(rs) < math.exp(wa - lse) else 1
            if side[i] == 0:
                lq += wa - lse
                lA += pa
                nt = _add(q, gs, ge, gb, gc, tmod, cA, mA, mark, touched, nt)
                nA += 1
            else:
                lq += wb - lse
                lB += pb
                nt = _add(q, gs, ge, gb, gc, tmod, cB, mB, mark, touched, nt)
                nB += 1
        # log L(A u B): its bins are the ones the two groups touched
        lU = 0.0
        for t in range(nt):
            b = touched[t]
            x = a[bin_mod[b]]
            lU += _log_rising(x, cA[b] + cB[b])
        for m in range(n_mod):
            lU -= _log_rising(da[m], mA[m] + mB[m])
        # log (split / merged) target ratio
        lr = log_gamma + math.lgamma(nA) + math.lgamma(nB) - math.lgamma(nA + nB) + lA + lB - lU
        if split:
            stats[0] += 1
            accept = math.log(_rand(rs) + 1e-300) < lr - lq
            if accept:
                k2 = _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free)
                if k2 < 0:
                    accept = False
                else:
                    stats[1] += 1
                    _move_group(ib, members, side, n, 1, k2, ka, gs, ge, gb, gc, tmod, slot, bin_mod, mod_weight,
                                table_dish, dish_bin, dish_mod, dish_tables)
        else:
            stats[2] += 1
            if u_merge < lq - lr:
                stats[3] += 1
                _move_group(ib, members, side, n, 1, ka, kb, gs, ge, gb, gc, tmod, slot, bin_mod, mod_weight,
                            table_dish, dish_bin, dish_mod, dish_tables)
                _remove_dish(kb, dish_list, dish_pos, n_dishes, dish_free, n_free)
                _reset_dish(kb, dish_bin, dish_mod)
        # empty the scratch groups
        for t in range(nt):
            b = touched[t]
            cA[b] = 0
            cB[b] = 0
            mark[b] = 0
        for m in range(n_mod):
            mA[m] = 0
            mB[m] = 0


@njit(inline="always")
def _row_ratio(ka, kb, dish_bin, dish_mod, bin_mod, mod_weight, a, da):
    """log L(A) + log L(B) - log L(A u B) of dish rows ``ka`` and ``kb`` (weighted counts back in feature units)."""
    r = 0.0
    for b in range(dish_bin.shape[1]):
        w = mod_weight[bin_mod[b]]
        ca = int(dish_bin[ka, b] / w + 0.5)
        cb = int(dish_bin[kb, b] / w + 0.5)
        if ca > 0 and cb > 0:
            x = a[bin_mod[b]]
            r += _log_rising(x, ca) + _log_rising(x, cb) - _log_rising(x, ca + cb)
    for m in range(dish_mod.shape[1]):
        ca = int(dish_mod[ka, m] / mod_weight[m] + 0.5)
        cb = int(dish_mod[kb, m] / mod_weight[m] + 0.5)
        r -= _log_rising(da[m], ca) + _log_rising(da[m], cb) - _log_rising(da[m], ca + cb)
    return r


@njit(inline="always")
def _move_group(ib, members, side, n, which, k_to, k_from, gs, ge, gb, gc, tmod, slot, bin_mod, mod_weight, table_dish,
                dish_bin, dish_mod, dish_tables):
    """Move table ``ib`` and the members on side ``which`` from dish ``k_from`` to ``k_to``."""
    for i in range(-1, n):
        if i >= 0 and side[i] != which:
            continue
        q = ib if i < 0 else members[i]
        for g in range(gs[q], ge[q]):
            b = gb[g]
            x = gc[g] * mod_weight[bin_mod[b]]
            dish_bin[k_from, b] -= x
            dish_bin[k_to, b] += x
        for m in range(tmod.shape[1]):
            x = tmod[q, m] * mod_weight[m]
            dish_mod[k_from, m] -= x
            dish_mod[k_to, m] += x
        table_dish[slot[q]] = k_to
        dish_tables[k_from] -= 1
        dish_tables[k_to] += 1


__all__ = ["split_merge"]
