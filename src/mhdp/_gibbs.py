"""Compiled kernels of the MHDP collapsed Gibbs sampler (Chinese restaurant franchise).

Private module: :class:`mhdp.model.MHDP` owns the state arrays and calls these
workers. Every kernel is single-threaded per chain and draws its random numbers
from numba's generator seeded at entry, so a seed gives the same chain bit for
bit; the parallel recognition kernel seeds each object's chain separately.

State layout (training)
-----------------------
Tokens (features) are stored per object, contiguously: object ``j`` owns
tokens ``obj_start[j]:obj_start[j+1]``. ``tok_bin`` is the global bin index
(``bin_offset[m] + x``), ``bin_mod`` maps a global bin to its modality.
Each object owns as many table *slots* as it has tokens (slot ids equal its
token ids); ``slot_perm[obj_start[j]:...]`` lists them, the first
``n_tables[j]`` being active (``slot_pos`` is the inverse permutation).
Dishes (categories) live in rows of ``dish_bin`` (weighted counts per global
bin) with ``dish_mod`` (weighted totals per modality), ``dish_inv`` (the
reciprocal of ``dish_mod + d_m alpha0_m``) and ``dish_tables`` (M_k);
``dish_list[:n_dishes[0]]`` lists the active ones, ``dish_free`` the free rows.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

_TINY = 1e-280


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
def _reset_dish(k, dish_bin, dish_mod, dish_inv, dish_ntok, dims, alpha0):
    for b in range(dish_bin.shape[1]):
        dish_bin[k, b] = 0.0
    for m in range(dish_mod.shape[1]):
        dish_mod[k, m] = 0.0
        dish_inv[k, m] = 1.0 / (dims[m] * alpha0[m])
    dish_ntok[k] = 0


@njit(cache=True)
def _activate_slot(j, obj_start, slot_perm, slot_pos, n_tables):
    """Activate the first free table slot of object j and return its id."""
    base = obj_start[j]
    s = slot_perm[base + n_tables[j]]
    n_tables[j] += 1
    return s


@njit(cache=True)
def _deactivate_slot(j, s, obj_start, slot_perm, slot_pos, n_tables):
    base = obj_start[j]
    p = slot_pos[s]
    lastp = base + n_tables[j] - 1
    other = slot_perm[lastp]
    slot_perm[p] = other
    slot_pos[other] = p
    slot_perm[lastp] = s
    slot_pos[s] = lastp
    n_tables[j] -= 1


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
    sequentially, which is the initialisation.
    """
    np.random.seed(seed)
    n_obj = obj_start.shape[0] - 1
    n_bins = dish_bin.shape[1]
    kcap = dish_bin.shape[0]
    fk = np.empty(kcap)
    tw = np.empty(n_bins)  # scratch for the table moves
    j = 0
    while obj_start[j + 1] <= start_token:
        j += 1
    maxtok = 0
    for jj in range(n_obj):
        nt = obj_start[jj + 1] - obj_start[jj]
        if nt > maxtok:
            maxtok = nt
    wts = np.empty(maxtok + 1)
    dwts = np.empty(kcap + 1)
    for i in range(start_token, tok_bin.shape[0]):
        while obj_start[j + 1] <= i:
            j += 1
        b = tok_bin[i]
        m = bin_mod[b]
        w = mod_weight[m]
        a0 = alpha0[m]
        t = tok_table[i]
        if t >= 0:
            # remove the token from its table and dish
            k = table_dish[t]
            table_n[t] -= w
            table_ntok[t] -= 1
            dish_bin[k, b] -= w
            dish_mod[k, m] -= w
            dish_ntok[k] -= 1
            if table_ntok[t] == 0:
                table_n[t] = 0.0
                _deactivate_slot(j, t, obj_start, slot_perm, slot_pos, n_tables)
                dish_tables[k] -= 1
                total_tables[0] -= 1
                if dish_tables[k] == 0:
                    _remove_dish(k, dish_list, dish_pos, n_dishes, dish_free, n_free)
                    _reset_dish(k, dish_bin, dish_mod, dish_inv, dish_ntok, dims, alpha0)
            if dish_pos[k] >= 0:
                if dish_ntok[k] == 0:
                    dish_mod[k, m] = 0.0
                dish_inv[k, m] = 1.0 / (dish_mod[k, m] + dims[m] * a0)
            tok_table[i] = -1
        # predictive of this feature under every active dish
        nd = n_dishes[0]
        mix = 0.0
        for q in range(nd):
            k = dish_list[q]
            f = (dish_bin[k, b] + a0) * dish_inv[k, m]
            fk[k] = f
            mix += dish_tables[k] * f
        fnew = 1.0 / dims[m]
        p_new = lam * (mix + gamma * fnew) / (total_tables[0] + gamma)
        base = obj_start[j]
        nt = n_tables[j]
        for q in range(nt):
            s = slot_perm[base + q]
            wts[q] = table_n[s] * fk[table_dish[s]]
        wts[nt] = p_new
        choice = _categorical(wts, nt + 1, np.random.random())
        if choice < nt:
            s = slot_perm[base + choice]
            k = table_dish[s]
        else:
            # a new table: choose its dish
            for q in range(nd):
                k = dish_list[q]
                dwts[q] = dish_tables[k] * fk[k]
            dwts[nd] = gamma * fnew
            dq = _categorical(dwts, nd + 1, np.random.random())
            if dq < nd:
                k = dish_list[dq]
            else:
                k = _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free)
                if k < 0:
                    return i
            s = _activate_slot(j, obj_start, slot_perm, slot_pos, n_tables)
            table_dish[s] = k
            table_n[s] = 0.0
            table_ntok[s] = 0
            dish_tables[k] += 1
            total_tables[0] += 1
        tok_table[i] = s
        table_n[s] += w
        table_ntok[s] += 1
        dish_bin[k, b] += w
        dish_mod[k, m] += w
        dish_ntok[k] += 1
        dish_inv[k, m] = 1.0 / (dish_mod[k, m] + dims[m] * a0)

    if not do_tables:
        return -1
    # ---- table (dish) moves -------------------------------------------------
    n_mod = dims.shape[0]
    order = np.empty(maxtok, dtype=np.int64)
    cnt = np.zeros(maxtok + 1, dtype=np.int64)
    cm = np.zeros(n_mod)
    logp = np.empty(kcap + 1)
    for b in range(n_bins):
        tw[b] = 0.0
    for j in range(n_obj):
        base = obj_start[j]
        ntok = obj_start[j + 1] - base
        if ntok == 0:
            continue
        # counting sort of the object's tokens by table slot (slot ids are token ids)
        for q in range(ntok + 1):
            cnt[q] = 0
        for i in range(base, base + ntok):
            cnt[tok_table[i] - base + 1] += 1
        for q in range(ntok):
            cnt[q + 1] += cnt[q]
        for i in range(base, base + ntok):
            r = tok_table[i] - base
            order[cnt[r]] = i
            cnt[r] += 1
        # cnt[r] is now the end of slot r's run; its start is cnt[r] - table_ntok
        ntab = n_tables[j]
        for q in range(ntab):
            s = slot_perm[base + q]
            r = s - base
            end = cnt[r]
            beg = end - table_ntok[s]
            k_old = table_dish[s]
            # remove the table from its dish
            for p in range(beg, end):
                i = order[p]
                b = tok_bin[i]
                m = bin_mod[b]
                w = mod_weight[m]
                dish_bin[k_old, b] -= w
                dish_mod[k_old, m] -= w
            dish_ntok[k_old] -= table_ntok[s]
            dish_tables[k_old] -= 1
            total_tables[0] -= 1
            dead = dish_tables[k_old] == 0
            if dead:
                _remove_dish(k_old, dish_list, dish_pos, n_dishes, dish_free, n_free)
                _reset_dish(k_old, dish_bin, dish_mod, dish_inv, dish_ntok, dims, alpha0)
            else:
                for mm in range(n_mod):
                    if dish_ntok[k_old] == 0:
                        dish_mod[k_old, mm] = 0.0
                    dish_inv[k_old, mm] = 1.0 / (dish_mod[k_old, mm] + dims[mm] * alpha0[mm])
            nd = n_dishes[0]
            # log-likelihood of the table's features under each dish and a new one
            best = -np.inf
            for q2 in range(nd + 1):
                if q2 < nd:
                    k = dish_list[q2]
                lp = 0.0
                prod = 1.0
                for mm in range(n_mod):
                    cm[mm] = 0.0
                for p in range(beg, end):
                    i = order[p]
                    b = tok_bin[i]
                    m = bin_mod[b]
                    w = mod_weight[m]
                    if q2 < nd:
                        num = dish_bin[k, b] + tw[b] + alpha0[m]
                        den = dish_mod[k, m] + cm[m] + dims[m] * alpha0[m]
                    else:
                        num = tw[b] + alpha0[m]
                        den = cm[m] + dims[m] * alpha0[m]
                    prod *= num / den
                    if prod < _TINY:
                        lp += np.log(prod)
                        prod = 1.0
                    tw[b] += w
                    cm[m] += w
                lp += np.log(prod)
                for p in range(beg, end):
                    tw[tok_bin[order[p]]] = 0.0
                if q2 < nd:
                    lp += np.log(dish_tables[k])
                else:
                    lp += np.log(gamma)
                logp[q2] = lp
                if lp > best:
                    best = lp
            for q2 in range(nd + 1):
                dwts[q2] = np.exp(logp[q2] - best)
            dq = _categorical(dwts, nd + 1, np.random.random())
            if dq < nd:
                k_new = dish_list[dq]
            else:
                k_new = _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free)
                if k_new < 0:
                    # No room: keep the table where it was (restore a dead dish row).
                    k_new = k_old
                    if dead:
                        # the row was just freed, so it can be taken back
                        k_new = _new_dish(dish_list, dish_pos, n_dishes, dish_free, n_free)
            table_dish[s] = k_new
            for p in range(beg, end):
                i = order[p]
                b = tok_bin[i]
                m = bin_mod[b]
                w = mod_weight[m]
                dish_bin[k_new, b] += w
                dish_mod[k_new, m] += w
            dish_ntok[k_new] += table_ntok[s]
            dish_tables[k_new] += 1
            total_tables[0] += 1
            for mm in range(n_mod):
                dish_inv[k_new, mm] = 1.0 / (dish_mod[k_new, mm] + dims[mm] * alpha0[mm])
    return -1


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
