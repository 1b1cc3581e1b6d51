"""Split-merge moves of the categories (mhdp._splitmerge) against the exact posterior of the tables' dishes."""

import math
from collections import Counter

import numpy as np
import pytest

from test_model import (EXACT_PROBLEM, _mismatches, exact_posterior, key_mismatches, log_crp, make_state, run_chain,
                        set_partitions)


def _tables(st):
    """Per active table slot: its token bins (the seating is what split-merge keeps fixed)."""
    out = {}
    tab = st.token_table()
    for i, s in enumerate(tab):
        out.setdefault(int(s), []).append(int(st.tok_bin[i]))
    return out


def _exact_dish_partitions(tables, bin_mod, dims, alpha0, gamma):
    """P(partition of the tables into dishes | seating): CRP(gamma) over tables times Dirichlet-multinomial marginals."""
    slots = sorted(tables)
    probs = {}
    for part in set_partitions(slots):
        lp = log_crp([len(p) for p in part], gamma)
        for group in part:
            for m, d in enumerate(dims):
                c = Counter(b for s in group for b in tables[s] if bin_mod[b] == m)
                n = sum(c.values())
                lp += sum(math.lgamma(alpha0[m] + v) - math.lgamma(alpha0[m]) for v in c.values())
                lp += math.lgamma(d * alpha0[m]) - math.lgamma(d * alpha0[m] + n)
        probs[frozenset(frozenset(p) for p in part)] = lp
    mx = max(probs.values())
    z = sum(math.exp(v - mx) for v in probs.values())
    return {k: math.exp(v - mx) / z for k, v in probs.items()}


def _dish_partition(st, slots):
    groups = {}
    for s in slots:
        groups.setdefault(int(st.table_dish[s]), set()).add(s)
    return frozenset(frozenset(g) for g in groups.values())


def test_split_merge_alone_samples_the_exact_posterior_of_the_dishes():
    """Seating fixed, only split-merge proposals: the tables' dish partition against its exact posterior (5 SE)."""
    objects = [[0, 0, 1], [1, 1, 0], [2, 3, 3], [3, 2], [0, 3]]
    dims, alpha0, gamma = [2, 2], [0.5, 1.0], 1.3
    st = make_state(objects, dims, [1.0, 1.0], alpha0)
    rng = np.random.default_rng(0)
    st.sweep(rng, 0.2, gamma)  # a seating with several tables per object, then frozen
    tables = _tables(st)
    slots = sorted(tables)
    assert 5 <= len(slots) <= 8, len(slots)
    exact = _exact_dish_partitions(tables, st.bin_mod, dims, alpha0, gamma)
    seen = []
    for _ in range(30_000):
        st._split_merge(rng, gamma, 1)
        seen.append(_dish_partition(st, slots))
        active = st.dish_list[: st.n_dishes[0]]
        assert st.dish_tables[active].sum() == len(slots)
    # the dish counts follow the tables moved
    for k in st.dish_list[: st.n_dishes[0]]:
        bins = [b for s in slots if st.table_dish[s] == k for b in tables[s]]
        np.testing.assert_allclose(st.dish_bin[k], np.bincount(bins, minlength=st.D))
    assert not key_mismatches(seen, exact)
    # the test can fail: the prior alone (every table likelihood ignored) is rejected by the same comparison
    prior = _exact_dish_partitions(tables, st.bin_mod, dims, [1e6, 1e6], gamma)
    assert key_mismatches(seen, prior)
    assert st.split_merge_stats[1] > 0 and st.split_merge_stats[3] > 0  # splits and merges were accepted


@pytest.mark.parametrize("w", [1.0, 2.5])
def test_gibbs_with_split_merge_matches_exact_enumeration(w):
    """Gibbs sweeps plus split-merge proposals keep the exact CRF posterior (EXACT_PROBLEM of test_model)."""
    P = EXACT_PROBLEM
    exact = exact_posterior(P["objects"], P["bin_mod"], P["dims"], P["alpha0"], P["lam"], P["gamma"], w, w)
    keys = run_chain(P["objects"], P["dims"], P["alpha0"], [w, w], P["lam"], P["gamma"], n_sweeps=20_000, seed=1,
                     split_merge=3)
    assert not _mismatches(keys, exact)


def test_split_merge_splits_what_gibbs_cannot():
    """One feature per variable (no repeats within an object): Gibbs alone stays merged, split-merge finds the classes."""
    from sklearn.metrics import adjusted_rand_score

    from mhdp.data import Dataset
    from mhdp.model import MHDP
    from mhdp.representation import Representation

    rng = np.random.default_rng(0)
    n_var, n_bins, per_class, n_class = 40, 4, 10, 6
    probs = rng.dirichlet(np.full(n_bins, 0.3), size=(n_class, n_var))
    labels = np.repeat(np.arange(n_class), per_class)
    x = np.zeros((labels.size, n_var * n_bins), dtype=np.int64)
    for j, c in enumerate(labels):
        for f in range(n_var):
            x[j, f * n_bins + rng.choice(n_bins, p=probs[c, f])] = 1
    ds = Dataset(("q",), {"q": x}, [f"o{j}" for j in range(labels.size)], labels)
    # one categorical over all bins (variables=None): the model the moves were built for; with one categorical
    # per variable (the default here) Gibbs alone gets further (ARI 0.66) but not there (tests/test_variables.py)
    gibbs = MHDP(n_iter=60, split_merge=0, random_state=0, representation=Representation(variables=None)).fit(ds)
    sm = MHDP(n_iter=60, split_merge=20, random_state=0, representation=Representation(variables=None)).fit(ds)
    a_gibbs = adjusted_rand_score(labels, gibbs.training_argmax_)
    a_sm = adjusted_rand_score(labels, sm.training_argmax_)
    assert a_sm >= 0.9 and a_gibbs < 0.5, (a_sm, a_gibbs)


def test_split_merge_is_reproducible_and_off_means_the_old_chain(small_data):
    from mhdp.model import MHDP

    a = MHDP(n_iter=10, split_merge=5, random_state=4).fit(small_data)
    b = MHDP(n_iter=10, split_merge=5, random_state=4).fit(small_data)
    np.testing.assert_array_equal(a.category_counts_, b.category_counts_)
    np.testing.assert_array_equal(a.log_joint_, b.log_joint_)
    off = MHDP(n_iter=10, split_merge=0, random_state=4).fit(small_data)
    st_rng_draws_differ = not np.array_equal(off.log_joint_, a.log_joint_)
    assert st_rng_draws_differ  # the proposals change the chain (the test can fail)


@pytest.mark.parametrize("weights", [[1.0, 1.0, 1.0], [1.0, 2.5, 0.4]])
def test_split_merge_keeps_the_state_consistent(weights):
    """Many tables per object, modality weights, dish rows growing: after every sweep with many proposals the dish
    counts, table counts and the free-row bookkeeping match the tokens' seats."""
    from mhdp._gibbs import TrainState

    rng = np.random.default_rng(5)
    counts = [rng.poisson(lam, size=(30, d)) + (np.arange(30)[:, None] % 3 == np.arange(d) % 3) for lam, d in
              ((2.0, 6), (0.5, 9), (3.0, 4))]
    st = TrainState.from_counts(counts, np.asarray(weights), np.array([0.5, 1.0, 2.0]), rng, kcap=2)
    w_tok = np.asarray(weights)[st.bin_mod[st.tok_bin]]
    for _ in range(40):
        st.sweep(rng, 3.0, 2.0, split_merge=50)
        active = np.sort(st.dish_list[: st.n_dishes[0]])
        assert len(set(active)) == active.size and np.all(st.dish_pos[active] >= 0)
        free = st.dish_free[: st.n_free[0]]
        assert not set(free) & set(active) and active.size + free.size == st.dish_bin.shape[0]
        dish = st.token_dish()
        want = np.zeros_like(st.dish_bin)
        np.add.at(want, (dish, st.tok_bin.astype(np.int64)), w_tok)
        np.testing.assert_allclose(st.dish_bin[active], want[active], atol=1e-9)
        np.testing.assert_allclose(st.dish_bin[free], 0.0, atol=1e-9)
        want_mod = np.zeros_like(st.dish_mod)
        np.add.at(want_mod, (dish, st.bin_mod[st.tok_bin]), w_tok)
        np.testing.assert_allclose(st.dish_mod[active], want_mod[active], atol=1e-9)
        tab = st.token_table()
        slots = np.unique(tab)
        np.testing.assert_array_equal(st.dish_tables[active], [np.sum(st.table_dish[slots] == k) for k in active])
    assert st.split_merge_stats[1] > 0 and st.split_merge_stats[3] > 0
