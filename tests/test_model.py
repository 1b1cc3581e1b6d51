"""The MHDP sampler against exact enumeration and exact conditionals, planted structure, reproducibility,
the estimator's conventions and model files."""

import dataclasses
import itertools
import math

import numpy as np
import pytest
import sklearn.base
from scipy import integrate, special
from sklearn.metrics import adjusted_rand_score

from mhdp import _recognize
from mhdp._gibbs import TrainState, resample_concentrations
from mhdp.errors import InputError, ModelFileError
from mhdp.data import PAPER_RESAMPLE, load_dataset
from mhdp.model import MHDP
from mhdp.representation import Representation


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


def exact_posterior(objects, bin_mod, dims, alpha0, lam, gamma, w_seat=1.0, w_emit=1.0):
    """Distribution of (number of categories, whether token 0 of objects 0 and 1 share a category).

    With one weight w for every modality the model is a proper joint: the seating a CRP of
    customers of weight w, i.e. an unweighted CRP(lam / w), and the emissions Dirichlet-multinomial
    with pseudo-count alpha0 / w (see the docstring of :mod:`mhdp.model`). ``w_seat`` and
    ``w_emit`` are that w in the seating and in the emissions (separate, to check that a sampler
    ignoring either would be caught).
    """
    lam = lam / w_seat
    alpha0 = [a / w_emit for a in alpha0]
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


def make_state(objects, dims, weights, alpha0):
    tok_bin = np.array([b for toks in objects for b in toks], dtype=np.int64)
    obj_start = np.concatenate([[0], np.cumsum([len(t) for t in objects])]).astype(np.int64)
    return TrainState(obj_start, tok_bin, dims, weights, alpha0)


def run_chain(objects, dims, alpha0, weights, lam, gamma, n_sweeps, seed, split_merge=0):
    st = make_state(objects, dims, weights, alpha0)
    rng = np.random.default_rng(seed)
    o0, o1 = st.obj_start[0], st.obj_start[1]
    n_tok = st.tok_bin.shape[0]
    keys = []
    for s in range(n_sweeps):
        st.sweep(rng, lam, gamma, split_merge=split_merge)
        tab = st.token_table()
        d0 = st.table_dish[tab[o0]]
        d1 = st.table_dish[tab[o1]]
        keys.append((st.n_categories, bool(d0 == d1)))
        # invariants of the state
        assert st.total_tables[0] == st.n_tables.sum()
        assert np.isclose(st.dish_bin[st.dish_list[: st.n_dishes[0]]].sum(), st.n_w.sum())
    assert st.tok_bin.shape[0] == n_tok
    return keys[100:]


def batch_se(x, n_batches=50):
    x = np.asarray(x, dtype=np.float64)
    b = np.array_split(x, n_batches)
    means = np.array([bb.mean() for bb in b])
    return means.std(ddof=1) / math.sqrt(n_batches)


def key_mismatches(keys, exact):
    """The (key, estimate, exact, se) of the keys of ``exact`` (probability >= 0.01) whose frequency in the chain's
    ``keys`` is more than 5 batch-means standard errors off."""
    bad = []
    for key, p in exact.items():
        if p < 0.01:
            continue
        ind = np.array([k == key for k in keys], dtype=np.float64)
        se = batch_se(ind)
        if abs(ind.mean() - p) >= 5 * se + 1e-3:
            bad.append((key, ind.mean(), p, se))
    return bad


def _mismatches(keys, exact):
    """:func:`key_mismatches` of the (number of categories, shared category) keys, and of their marginal number of
    categories."""
    bad = key_mismatches(keys, exact)
    # marginal number of categories
    for K in {k for k, _ in exact}:
        p = sum(v for (kk, _), v in exact.items() if kk == K)
        if p < 0.01:
            continue
        ind = np.array([k == K for k, _ in keys], dtype=np.float64)
        se = batch_se(ind)
        if abs(ind.mean() - p) >= 5 * se + 1e-3:
            bad.append((K, ind.mean(), p, se))
    return bad


EXACT_PROBLEM = dict(objects=[[0, 1, 0], [1, 3], [2]], bin_mod=np.array([0, 0, 1, 1]), dims=[2, 2], alpha0=[0.5, 1.0],
                     lam=0.7, gamma=1.3)


@pytest.mark.parametrize("w", [1.0, 2.5])
def test_sampler_matches_exact_enumeration(w):
    """The chain's (number of categories, shared category) against the exact posterior, weights w."""
    P = EXACT_PROBLEM
    exact = exact_posterior(P["objects"], P["bin_mod"], P["dims"], P["alpha0"], P["lam"], P["gamma"], w, w)
    keys = run_chain(P["objects"], P["dims"], P["alpha0"], [w, w], P["lam"], P["gamma"], n_sweeps=20_000, seed=0)
    assert not _mismatches(keys, exact)
    if w != 1.0:
        # the test can fail: a sampler ignoring the weight in the seating or in the emissions
        # would have one of these posteriors, and the same comparison rejects both
        for w_seat, w_emit in [(1.0, w), (w, 1.0)]:
            wrong = exact_posterior(P["objects"], P["bin_mod"], P["dims"], P["alpha0"], P["lam"], P["gamma"],
                                    w_seat, w_emit)
            assert _mismatches(keys, wrong), (w_seat, w_emit)


# ---------------------------------------------------------------- one token move, modality-specific weights
def _token_move_outcomes(st, i, lam, gamma, weights):
    """Exact conditional of token i's new seat given the others, from the state's assignments.

    Keys: ("table", other tokens at the table) or ("new", tokens of the dish, or None for a new dish).
    The formula: existing table t of i's object: W_t^-i * f_k(x_i); new table with dish k:
    lam M_k^-i f_k(x_i) / (M^-i + gamma); new table, new dish: lam gamma / d_m / (M^-i + gamma),
    f_k(x) = (n_kx^-i + alpha0_m) / (n_km^-i + d_m alpha0_m) in weighted counts (W and n weighted
    with ``weights``).
    """
    n = st.tok_bin.shape[0]
    weights = np.asarray(weights, dtype=np.float64)
    w_tok = weights[st.bin_mod[st.tok_bin]]
    tab = st.token_table()
    dish = st.table_dish[tab].astype(np.int64)
    j_i = int(np.searchsorted(st.obj_start, i, side="right") - 1)
    b = int(st.tok_bin[i])
    m = int(st.bin_mod[b])
    a0 = st.alpha0[m]
    dA = st.dims[m] * a0
    others = [q for q in range(n) if q != i]
    tables = {}  # table id -> tokens (without i)
    for q in others:
        tables.setdefault(tab[q], []).append(q)
    tab_dish = {t: dish[qs[0]] for t, qs in tables.items()}
    dishes = sorted(set(tab_dish.values()))

    def f(k):
        toks = [q for q in others if dish[q] == k]
        nb = sum(w_tok[q] for q in toks if st.tok_bin[q] == b)
        nm = sum(w_tok[q] for q in toks if st.bin_mod[st.tok_bin[q]] == m)
        return (nb + a0) / (nm + dA)

    M = {k: sum(1 for t in tab_dish if tab_dish[t] == k) for k in dishes}
    Mtot = sum(M.values())
    out = {}
    for t, qs in tables.items():
        if st.obj_start[j_i] <= qs[0] < st.obj_start[j_i + 1]:
            out[("table", frozenset(qs))] = sum(w_tok[q] for q in qs) * f(tab_dish[t])
    for k in dishes:
        out[("new", frozenset(q for q in others if dish[q] == k))] = lam * M[k] * f(k) / (Mtot + gamma)
    out[("new", None)] = lam * gamma / st.dims[m] / (Mtot + gamma)
    z = sum(out.values())
    return {k: v / z for k, v in out.items()}


def _seat_of(st, i):
    tab = st.token_table()
    mates = frozenset(int(q) for q in np.flatnonzero(tab == tab[i]) if q != i)
    if mates:
        return ("table", mates)
    k = st.table_dish[tab[i]]
    dish_toks = frozenset(int(q) for q in np.flatnonzero(st.table_dish[tab] == k) if q != i)
    return ("new", dish_toks or None)


@pytest.mark.parametrize("last_object", [[3, 3, 0, 4, 1, 2], [3, 2, 4, 2, 3, 0]], ids=["modality1", "modality0"])
def test_token_move_matches_its_conditional_with_modality_weights(last_object):
    """With weights differing by modality there is no joint to enumerate (see mhdp.model's docstring):
    check one token's move against the formula of its conditional, the rest of the state fixed.

    The moving token is the last one (``first_token`` = it, so no other token moves, and no
    table moves); the state before it comes from a few full sweeps.
    """
    lam, gamma = 0.9, 1.4
    dims, weights, alpha0 = [2, 3], [0.4, 2.5], [0.7, 0.3]  # bins 0-1: modality 0, bins 2-4: modality 1
    objects = [[0, 2, 3, 4, 1, 2, 0], last_object]
    st0 = make_state(objects, dims, weights, alpha0)
    rng = np.random.default_rng(3)
    for _ in range(30):
        st0.sweep(rng, lam, gamma)
    i = st0.tok_bin.shape[0] - 1
    exact = _token_move_outcomes(st0, i, lam, gamma, weights)
    assert len(exact) >= 4
    counts = {}
    N = 20_000
    rng = np.random.default_rng(17)
    for _ in range(N):
        st = st0.copy()
        st.sweep(rng, lam, gamma, do_tables=False, first_token=i)
        key = _seat_of(st, i)
        counts[key] = counts.get(key, 0) + 1
    assert set(counts) <= set(exact), set(counts) - set(exact)

    def off(probs):
        return [(k, counts.get(k, 0) / N, p) for k, p in probs.items()
                if abs(counts.get(k, 0) / N - p) >= 5 * math.sqrt(p * (1 - p) / N) + 1e-3]

    assert not off(exact)
    # the test can fail: the same formula with unit weights (a sampler ignoring them) is rejected
    assert off(_token_move_outcomes(st0, i, lam, gamma, [1.0, 1.0]))


# ---------------------------------------------------------------- hyperparameter resampling
def _exact_moments(log_density, lo, hi, qs):
    """Mean and quantiles of a density on (0, inf) given by its log, integrated numerically in log x."""
    u = np.linspace(np.log(lo), np.log(hi), 200_001)
    x = np.exp(u)
    ld = log_density(x) + u  # dx = x du
    d = np.exp(ld - ld.max())
    cdf = integrate.cumulative_trapezoid(d, u, initial=0.0)
    z = cdf[-1]
    mean = integrate.trapezoid(d * x, u) / z
    return mean, [float(np.interp(q, cdf / z, x)) for q in qs]


def test_hyperparameter_resampling_matches_exact_conditionals():
    """The auxiliary-variable updates of gamma and lambda, with tables and dishes fixed, against
    p(gamma | K, T) ~ Gamma(a, b) gamma^K G(gamma)/G(gamma+T) and
    p(lam | T, n) ~ Gamma(a, b) lam^T prod_j G(lam)/G(lam+n_j) (weighted sizes n_j)."""
    a, b = 1.5, 0.8
    n_w = np.array([3.5, 7.25, 2.0, 12.5])
    n_tables = np.array([2, 3, 1, 4])
    T, K = int(n_tables.sum()), 4
    rng = np.random.default_rng(11)
    lam, gamma = 1.0, 1.0
    N = 30_000
    draws = np.empty((N, 2))
    for r in range(N):
        lam, gamma = resample_concentrations(rng, lam, gamma, n_w, n_tables, K, a, b, n_rounds=1)
        draws[r] = lam, gamma

    def log_p_gamma(g, K=K, T=T):
        return (a - 1) * np.log(g) - b * g + K * np.log(g) + special.gammaln(g) - special.gammaln(g + T)

    def log_p_lam(x, T=T):
        return ((a - 1) * np.log(x) - b * x + T * np.log(x)
                + sum(special.gammaln(x) - special.gammaln(x + nj) for nj in n_w))

    qs = (0.1, 0.5, 0.9)

    def mismatches(samples, log_density):
        mean, quant = _exact_moments(log_density, 1e-8, 1e4, qs)
        bad = []
        if abs(samples.mean() - mean) >= 5 * batch_se(samples):
            bad.append(("mean", samples.mean(), mean))
        for q, xq in zip(qs, quant):
            ind = (samples <= xq).astype(np.float64)
            if abs(ind.mean() - q) >= 5 * batch_se(ind):
                bad.append((q, ind.mean(), q))
        return bad

    assert not mismatches(draws[:, 1], log_p_gamma)
    assert not mismatches(draws[:, 0], log_p_lam)
    # the test can fail: one dish or one table fewer in the target is rejected
    assert mismatches(draws[:, 1], lambda g: log_p_gamma(g, K=K - 1))
    assert mismatches(draws[:, 0], lambda x: log_p_lam(x, T=T - 1))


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
    assert np.all(np.isfinite(m.log_joint_)) and m.log_joint_.shape == (150,)


def test_same_seed_same_result(synthetic_small):
    a = MHDP(n_iter=20, random_state=5).fit(synthetic_small)
    b = MHDP(n_iter=20, random_state=5).fit(synthetic_small)
    c = MHDP(n_iter=20, random_state=6).fit(synthetic_small)
    np.testing.assert_array_equal(a.category_counts_, b.category_counts_)
    np.testing.assert_array_equal(a.log_joint_, b.log_joint_)
    assert not np.array_equal(a.log_joint_, c.log_joint_)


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
    for kw in (dict(gamma=1e308), dict(lam=2e6), dict(weights={"m1": 1e300}), dict(alpha0=float("inf")),
               dict(alpha0={"m2": 0.0}), dict(hyper_prior=(1.0,))):
        with pytest.raises(InputError):
            MHDP(n_iter=2, **kw).fit(synthetic_small)
    with pytest.raises(InputError, match="at most 1e"):
        MHDP(n_iter=2, gamma=1e308).fit(synthetic_small)
    with pytest.raises(InputError, match="at most 1e"):
        MHDP(n_iter=2).fit(_with_settings(synthetic_small, {"m1": {"weight": 1e300}}))


def test_recognize_bad_observation(fitted_synthetic):
    from mhdp.errors import DataError

    with pytest.raises(DataError, match="unknown modality"):
        fitted_synthetic.recognize({"zz": np.ones(10)})
    with pytest.raises(DataError, match="bins"):
        fitted_synthetic.recognize({"m1": np.ones(3)})
    with pytest.raises(DataError, match="empty"):
        fitted_synthetic.recognize({"m1": np.zeros(10)})


def test_hyperparameter_resampling_in_fit(synthetic_small):
    """fit with resample_hyper records the concentrations it used (checked exactly above)."""
    m = MHDP(n_iter=10, lam=5.0, gamma=5.0, resample_hyper=True, random_state=0).fit(synthetic_small)
    assert m.lam_trace_.shape == (10,) and np.all(m.lam_trace_ > 0) and np.all(m.gamma_trace_ > 0)
    assert (m.lam_, m.gamma_) == (m.lam_trace_[-1], m.gamma_trace_[-1])
    assert len(set(m.lam_trace_)) == 10


# ---------------------------------------------------------------- estimator conventions
def test_sklearn_clone_and_params():
    m = MHDP(n_iter=7, alpha0={"m1": 0.5}, weights=2.0, random_state=3)
    c = sklearn.base.clone(m)
    assert c is not m and c.get_params(deep=True) == m.get_params(deep=True)
    assert c.get_params()["alpha0"] == {"m1": 0.5}
    assert c.set_params(lam=0.3, n_iter=2) is c and c.lam == 0.3 and c.n_iter == 2
    with pytest.raises(ValueError):
        c.set_params(nonsense=1)
    # the constructor only stores: nothing is validated before fit
    bad = MHDP(lam=-1, alpha0="x")
    assert bad.lam == -1 and sklearn.base.clone(bad).alpha0 == "x"
    assert set(MHDP().get_params()) == {"n_iter", "lam", "gamma", "alpha0", "weights", "representation", "split_merge",
                                        "resample_hyper", "hyper_prior", "random_state"}


@pytest.mark.parametrize("make_rs", [lambda: None, lambda: np.random.default_rng(42)], ids=["None", "Generator"])
def test_seed_is_recorded_and_refits(synthetic_small, make_rs, tmp_path):
    a = MHDP(n_iter=5, random_state=make_rs()).fit(synthetic_small)
    assert isinstance(a.seed_, int)
    b = MHDP(n_iter=5, random_state=a.seed_).fit(synthetic_small)
    np.testing.assert_array_equal(a.category_counts_, b.category_counts_)
    np.testing.assert_array_equal(a.log_joint_, b.log_joint_)
    assert MHDP.load(a.save(tmp_path / "m.npz")).seed_ == a.seed_


def test_int_seed_is_the_seed(synthetic_small):
    a = MHDP(n_iter=3, random_state=9).fit(synthetic_small)
    assert a.seed_ == 9
    # a Generator draws the seed: the same Generator state gives the same fit
    g1 = MHDP(n_iter=3, random_state=np.random.default_rng(5)).fit(synthetic_small)
    g2 = MHDP(n_iter=3, random_state=np.random.default_rng(5)).fit(synthetic_small)
    assert g1.seed_ == g2.seed_
    np.testing.assert_array_equal(g1.category_counts_, g2.category_counts_)


def _with_settings(ds, settings):
    return dataclasses.replace(ds, settings=settings)


@pytest.mark.parametrize(
    "key, attr, file_value, caller_number, default",
    [("alpha0", "alpha0_", 0.5, 3.0, 2.0), ("weight", "weights_", 1.5, 0.75, 1.0), ("resample", "resample_", 50, 40, None)],
)
def test_modality_settings_caller_then_file_then_default(synthetic_small, key, attr, file_value, caller_number, default):
    """weight, alpha0 and resample are read the same way: the caller's value, else modalities.toml, else the default."""
    param = {"alpha0": "alpha0", "weight": "weights", "resample": "resample"}[key]

    def setting(v):  # resample is the representation's; weights and alpha0 the model's own
        return {"representation": Representation(resample=v)} if param == "resample" else {param: v}

    ds = _with_settings(synthetic_small, {"m1": {key: file_value}, "m2": {key: file_value}})
    from_file = MHDP(n_iter=2, random_state=0).fit(ds)
    got = getattr(from_file, attr)
    assert got["m1"] == got["m2"] == file_value and all(got[m] == default for m in ds.modalities[2:])
    # the file's value is what the sampler used: same fit as passing it explicitly
    explicit = MHDP(n_iter=2, random_state=0, **setting({"m1": file_value, "m2": file_value})).fit(synthetic_small)
    np.testing.assert_array_equal(from_file.category_counts_, explicit.category_counts_)
    np.testing.assert_array_equal(from_file.log_joint_, explicit.log_joint_)
    # a dict overrides the modalities it names only; a number overrides every modality
    part = getattr(MHDP(n_iter=2, random_state=0, **setting({"m1": caller_number})).fit(ds), attr)
    assert part["m1"] == caller_number and part["m2"] == file_value and part["m3"] == default
    every = getattr(MHDP(n_iter=2, random_state=0, **setting(caller_number)).fit(ds), attr)
    assert set(every.values()) == {caller_number}


def test_real_data_categories_and_twins(real_data_dir):
    """Experiment 1: all modalities of each test object land in its training twin's category."""
    tr = load_dataset(real_data_dir)
    te = load_dataset(real_data_dir, split="test")
    hits = []
    for seed in range(3):
        m = MHDP(n_iter=200, random_state=seed, representation=Representation(resample=PAPER_RESAMPLE)).fit(tr)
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
    _recognize.recognize_many(np.arange(1, n_chains + 1, dtype=np.int64), starts, tok, bin_mod, np.ones(2), theta, np.log(theta),
                          prior, lam, 50, per, 1, out)
    chain_means = out.mean(axis=1)  # (chains, 3): independent replicates
    est = chain_means.mean(axis=0)
    se = chain_means.std(axis=0, ddof=1) / math.sqrt(n_chains)
    assert np.all(np.abs(est - mean) < 5 * se + 2e-3), (est, mean, se)
