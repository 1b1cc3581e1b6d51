"""The MHDP sampler against exact enumeration, planted structure, reproducibility and model files."""

import itertools
import math

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from mhdp import _gibbs
from mhdp.errors import InputError, ModelFileError
from mhdp.data import PAPER_RESAMPLE, load_dataset
from mhdp.model import MHDP, _TrainState


# ---------------------------------------------------------------- exact CRF posterior
def set_partitions(items):
    items = list(items)
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for part in set_partitions(rest):
        for i in range(len(part)):
            yield part[:i] + [[first] + part[i]] + part[i + 1:]
        yield [[first]] + part


def log_crp(sizes, conc):
    n = sum(sizes)
    return len(sizes) * math.log(conc) + sum(math.lgamma(s) for s in sizes) + math.lgamma(conc) - math.lgamma(conc + n)


def exact_posterior(objects, bin_mod, dims, alpha0, lam, gamma):
    """Distribution of (number of categories, whether token 0 of objects 0 and 1 share a category)."""
    probs = {}
    per_obj = [list(set_partitions(range(len(toks)))) for toks in objects]
    for seating in itertools.product(*per_obj):
        tables = [(j, tuple(t)) for j, part in enumerate(seating) for t in part]
        lp_t = sum(log_crp([len(t) for t in part], lam) for part in seating)
        for dishes in set_partitions(range(len(tables))):
            lp = lp_t + log_crp([len(d) for d in dishes], gamma)
            dish_of = {}
            for k, d in enumerate(dishes):
                counts = np.zeros(len(bin_mod))
                for ti in d:
                    j, toks = tables[ti]
                    dish_of[ti] = k
                    for i in toks:
                        counts[objects[j][i]] += 1
                for m in range(len(dims)):
                    c = counts[bin_mod == m]
                    a = alpha0[m]
                    lp += math.lgamma(dims[m] * a) - math.lgamma(c.sum() + dims[m] * a)
                    lp += sum(math.lgamma(x + a) - math.lgamma(a) for x in c)
            # category of token 0 of each object
            cat0 = []
            for j in range(2):
                ti = next(q for q, (jj, toks) in enumerate(tables) if jj == j and 0 in toks)
                cat0.append(dish_of[ti])
            key = (len(dishes), cat0[0] == cat0[1])
            probs[key] = probs.get(key, 0.0) + math.exp(lp)
    z = sum(probs.values())
    return {k: v / z for k, v in probs.items()}


def run_chain(objects, bin_mod, dims, alpha0, lam, gamma, n_sweeps, seed):
    tok_bin = np.array([b for toks in objects for b in toks], dtype=np.int64)
    lens = [len(t) for t in objects]
    obj_start = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    dims = np.asarray(dims, dtype=np.int64)
    avec = np.asarray(alpha0, dtype=np.float64)
    w = np.ones(len(dims))
    st = _TrainState(tok_bin.shape[0], len(objects), obj_start, len(dims), len(bin_mod), dims, avec)
    rng = np.random.default_rng(seed)
    keys = []
    for s in range(n_sweeps):
        start = 0
        while True:
            st.ensure_capacity()
            stop = _gibbs.gibbs_sweep(
                int(rng.integers(0, 2**32 - 1)), start, obj_start, tok_bin, st.tok_table, bin_mod, w, avec, dims, lam, gamma,
                st.table_n, st.table_ntok, st.table_dish, st.slot_perm, st.slot_pos, st.n_tables,
                st.dish_bin, st.dish_mod, st.dish_inv, st.dish_tables, st.dish_ntok, st.dish_list,
                st.dish_pos, st.n_dishes, st.dish_free, st.n_free, st.total_tables, True)
            if stop < 0:
                break
            st.grow()
            start = stop
        d0 = st.table_dish[st.tok_table[obj_start[0]]]
        d1 = st.table_dish[st.tok_table[obj_start[1]]]
        keys.append((int(st.n_dishes[0]), bool(d0 == d1)))
        # invariants of the state
        assert st.total_tables[0] == st.n_tables.sum()
        assert np.isclose(st.dish_bin[st.dish_list[: st.n_dishes[0]]].sum(), tok_bin.shape[0])
    return keys[100:]


def batch_se(x, n_batches=50):
    x = np.asarray(x, dtype=np.float64)
    b = np.array_split(x, n_batches)
    means = np.array([bb.mean() for bb in b])
    return means.std(ddof=1) / math.sqrt(n_batches)


def test_sampler_matches_exact_enumeration():
    bin_mod = np.array([0, 0, 1, 1], dtype=np.int64)
    dims = [2, 2]
    alpha0 = [0.5, 1.0]
    objects = [[0, 1, 0], [1, 3], [2]]
    exact = exact_posterior(objects, bin_mod, dims, alpha0, lam=0.7, gamma=1.3)
    keys = run_chain(objects, bin_mod, dims, alpha0, 0.7, 1.3, n_sweeps=40_000, seed=0)
    for key, p in exact.items():
        if p < 0.01:
            continue
        ind = np.array([k == key for k in keys], dtype=np.float64)
        se = batch_se(ind)
        assert abs(ind.mean() - p) < 5 * se + 1e-3, (key, ind.mean(), p, se)
    # marginal number of categories
    for K in {k for k, _ in exact}:
        p = sum(v for (kk, _), v in exact.items() if kk == K)
        if p < 0.01:
            continue
        ind = np.array([k == K for k, _ in keys], dtype=np.float64)
        assert abs(ind.mean() - p) < 5 * batch_se(ind) + 1e-3


# ---------------------------------------------------------------- planted structure
def test_recovers_planted_classes(synthetic_small):
    pure = synthetic_small.labels < 14
    aris = []
    for seed in range(3):
        m = MHDP(n_iter=200, random_state=seed).fit(synthetic_small)
        aris.append(adjusted_rand_score(synthetic_small.labels[pure], m.training_argmax_[pure]))
    assert np.median(aris) >= 0.9, aris


def test_posterior_rows_and_emissions(fitted_synthetic):
    m = fitted_synthetic
    np.testing.assert_allclose(m.category_posterior_.sum(axis=1), 1.0)
    for mod, e in m.emissions_.items():
        assert e.shape == (m.n_categories_ + 1, m.dims_[mod])
        np.testing.assert_allclose(e.sum(axis=1), 1.0)
    assert np.all(np.isfinite(m.log_likelihood_)) and m.log_likelihood_.shape == (150,)


def test_same_seed_same_result(synthetic_small):
    a = MHDP(n_iter=20, random_state=5).fit(synthetic_small)
    b = MHDP(n_iter=20, random_state=5).fit(synthetic_small)
    c = MHDP(n_iter=20, random_state=6).fit(synthetic_small)
    np.testing.assert_array_equal(a.category_counts_, b.category_counts_)
    np.testing.assert_array_equal(a.log_likelihood_, b.log_likelihood_)
    assert not np.array_equal(a.log_likelihood_, c.log_likelihood_)


def test_recognition_seeded_and_thread_independent(fitted_synthetic, synthetic_small):
    import numba

    obs = synthetic_small.observation(4, ["m1", "m2", "m3"])
    r1 = fitted_synthetic.recognize(obs, 200, n_chains=2, random_state=3)
    r2 = fitted_synthetic.recognize(obs, 200, n_chains=2, random_state=3)
    np.testing.assert_array_equal(r1.samples, r2.samples)
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        r3 = fitted_synthetic.recognize(obs, 200, n_chains=2, random_state=3)
    finally:
        numba.set_num_threads(old)
    np.testing.assert_array_equal(r1.samples, r3.samples)
    assert r1.samples.shape == (200, fitted_synthetic.n_categories_ + 1)
    np.testing.assert_allclose(r1.samples.sum(axis=1), 1.0)
    # batch recognition gives every object the samples it gets alone
    rb = fitted_synthetic.recognize_batch([obs, obs], 200, n_chains=2, random_state=np.random.default_rng(9))
    ra = fitted_synthetic.recognize(obs, 200, n_chains=2, random_state=np.random.default_rng(9))
    np.testing.assert_array_equal(rb[0].samples, ra.samples)


def test_recognition_of_training_objects(fitted_synthetic, synthetic_small):
    """All modalities of a pure training object: recognition agrees with the training state."""
    m = fitted_synthetic
    pure = np.flatnonzero(synthetic_small.labels < 14)
    recs = m.recognize_batch([synthetic_small.observation(j) for j in pure], 300, random_state=0)
    agree = np.mean([r.argmax == m.training_argmax_[j] for r, j in zip(recs, pure)])
    assert agree >= 0.95


def test_cross_modal_prediction(fitted_synthetic, synthetic_small):
    """Predicting modality 2 from the other modalities beats the marginal over training objects."""
    m = fitted_synthetic
    truth = synthetic_small.class_distributions
    errs, base = [], []
    marg = m.training_counts_["m2"].sum(axis=0) / m.training_counts_["m2"].sum()
    for j in range(0, 42, 3):
        obs = {k: v for k, v in synthetic_small.observation(j).items() if k != "m2"}
        p = m.predict_modality(obs, "m2", n_samples=200, random_state=0)
        np.testing.assert_allclose(p.sum(), 1.0)
        t = truth[synthetic_small.labels[j], 1]
        errs.append(np.abs(p - t).sum())
        base.append(np.abs(marg - t).sum())
    assert np.mean(errs) < 0.6 * np.mean(base)
    h = m.sample_modality(obs, "m2", n_features=50, random_state=1)
    assert h.sum() == 50 and h.shape == (m.dims_["m2"],)


def test_save_load_round_trip(fitted_synthetic, synthetic_small, tmp_path):
    p = fitted_synthetic.save(tmp_path / "model.npz")
    loaded = MHDP.load(p)
    assert loaded.n_categories_ == fitted_synthetic.n_categories_
    np.testing.assert_array_equal(loaded.training_argmax_, fitted_synthetic.training_argmax_)
    obs = synthetic_small.observation(7, ["m1", "m5"])
    a = fitted_synthetic.recognize(obs, 100, random_state=11)
    b = loaded.recognize(obs, 100, random_state=11)
    np.testing.assert_array_equal(a.samples, b.samples)
    assert loaded.get_params() == fitted_synthetic.get_params()
    # no temporary files left behind
    assert [q.name for q in tmp_path.iterdir()] == ["model.npz"]


def test_bad_model_files(tmp_path):
    p = tmp_path / "junk.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(ModelFileError):
        MHDP.load(p)
    with pytest.raises(ModelFileError):
        MHDP.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ModelFileError):
        MHDP.load(tmp_path / "other.npz")


def test_bad_parameters(synthetic_small):
    with pytest.raises(InputError, match="lam"):
        MHDP(lam=-1).fit(synthetic_small)
    with pytest.raises(InputError, match="n_iter"):
        MHDP(n_iter=0).fit(synthetic_small)
    with pytest.raises(InputError, match="unknown modalities"):
        MHDP(n_iter=2, weights={"zz": 1.0}).fit(synthetic_small)
    with pytest.raises(InputError, match="random_state"):
        MHDP(n_iter=2, random_state="x").fit(synthetic_small)
    with pytest.raises(InputError, match="not fitted"):
        MHDP().recognize({"m1": np.ones(10)})


def test_recognize_bad_observation(fitted_synthetic):
    from mhdp.errors import DataError

    with pytest.raises(DataError, match="unknown modality"):
        fitted_synthetic.recognize({"zz": np.ones(10)})
    with pytest.raises(DataError, match="bins"):
        fitted_synthetic.recognize({"m1": np.ones(3)})
    with pytest.raises(DataError, match="empty"):
        fitted_synthetic.recognize({"m1": np.zeros(10)})


def test_hyperparameter_resampling_moves(synthetic_small):
    m = MHDP(n_iter=30, lam=5.0, gamma=5.0, resample_hyper=True, random_state=0).fit(synthetic_small)
    assert m.lam_ != 5.0 and m.gamma_ != 5.0
    assert np.all(m.lam_trace_ > 0) and np.all(m.gamma_trace_ > 0)


def test_weights_change_the_fit(synthetic_small):
    a = MHDP(n_iter=10, random_state=0).fit(synthetic_small)
    b = MHDP(n_iter=10, random_state=0, weights={"m1": 3.0}).fit(synthetic_small)
    assert not np.array_equal(a.category_counts_, b.category_counts_)


# ---------------------------------------------------------------- the real data
def test_real_data_categories_and_twins(real_data_dir):
    """Experiment 1: all modalities of each test object land in its training twin's category."""
    tr = load_dataset(real_data_dir)
    te = load_dataset(real_data_dir, split="test")
    hits = []
    for seed in range(3):
        m = MHDP(n_iter=200, resample=PAPER_RESAMPLE, random_state=seed).fit(tr)
        assert 6 <= len(set(m.training_argmax_)) <= 9
        recs = m.recognize_batch([te.observation(j) for j in range(17)], 500, random_state=seed)
        hits.append(sum(r.argmax == m.training_argmax_[j] for j, r in enumerate(recs)))
    assert np.mean(hits) >= 16, hits


def test_recognition_chain_matches_exact_enumeration():
    """The recognition kernel (training state fixed) against the exact posterior mean of pi."""
    theta = np.array([[0.7, 0.2, 0.1, 0.6, 0.4],      # category 0 (bins 0-2: modality 0, bins 3-4: modality 1)
                      [0.1, 0.3, 0.6, 0.2, 0.8],      # category 1
                      [1 / 3, 1 / 3, 1 / 3, 0.5, 0.5]])  # not-yet-seen: the prior predictive
    prior = np.array([3.0, 2.0, 0.8])  # M_k and gamma
    lam = 0.6
    tokens = [0, 2, 3, 4, 1]
    bin_mod = np.array([0, 0, 0, 1, 1], dtype=np.int64)
    # exact: seating ~ CRP(lam); each table's category ~ prior / sum(prior); features ~ theta
    mean = np.zeros(3)
    z = 0.0
    for part in set_partitions(range(len(tokens))):
        lp_seat = log_crp([len(t) for t in part], lam)
        for cats in itertools.product(range(3), repeat=len(part)):
            lp = lp_seat
            pi = np.zeros(3)
            for t, k in zip(part, cats):
                lp += math.log(prior[k] / prior.sum()) + sum(math.log(theta[k, tokens[i]]) for i in t)
                pi[k] += len(t)
            p = math.exp(lp)
            z += p
            mean += p * pi / len(tokens)
    mean /= z
    n_chains, per = 8, 5000
    out = np.zeros((n_chains, per, 3))
    tok = np.tile(np.array(tokens, dtype=np.int64), n_chains)
    starts = np.arange(0, len(tokens) * (n_chains + 1), len(tokens), dtype=np.int64)
    _gibbs.recognize_many(np.arange(1, n_chains + 1, dtype=np.int64), starts, tok, bin_mod, np.ones(2), theta, np.log(theta),
                          prior, lam, 50, per, 1, out)
    chain_means = out.mean(axis=1)  # (chains, 3): independent replicates
    est = chain_means.mean(axis=0)
    se = chain_means.std(axis=0, ddof=1) / math.sqrt(n_chains)
    assert np.all(np.abs(est - mean) < 5 * se + 2e-3), (est, mean, se)
