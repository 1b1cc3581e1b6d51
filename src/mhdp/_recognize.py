"""Compiled recognition of new objects with the training state fixed.

Private module: :meth:`mhdp.model.MHDP.recognize_batch` builds the token
arrays and calls :func:`recognize_many`. The training emissions and table
counts stay as learned (the paper fixes the training latent variables); only
the new object's tables and their dishes are sampled. Each chain seeds
numba's generator with its own seed, so the result does not depend on the
number of threads.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._crf import _categorical

__all__ = ["recognize_many"]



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
