"""Information gain about the label, and P(label | category) (mhdp.labels, mhdp.infogain.label_information_gain)."""

import itertools

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multinomial

from mhdp.active import ModelPerception, RecognitionSettings
from mhdp.errors import InputError
from mhdp.infogain import (_prepare, exact_information_gain, exact_label_information_gain, information_gain,
                           label_information_gain)
from mhdp.labels import label_evidence, label_table, loo_label_scores, SMOOTHING_GRID


def _instance(seed, c=4, n_rows=6, conc=0.3):
    rng = np.random.default_rng(seed)
    pi = rng.dirichlet(np.full(c, conc), size=n_rows)
    ems = [rng.dirichlet(np.ones(3), size=c), rng.dirichlet(np.ones(2), size=c)]
    q = np.array([[1, 0], [1, 0], [0, 1], [0, 1]], float) * 0.9 + 0.05
    return pi, ems, q[:c] / q[:c].sum(1, keepdims=True), [3, 2]


def _mi_by_joint(pi, q, ems, counts):
    """I(L; X) from the joint table P(l, x) = (1/S) sum_s P(l|s) P(x|s), built with scipy's multinomial pmf."""
    s = pi.shape[0]
    outcomes = []
    for e, n in zip(ems, counts):
        d = e.shape[1]
        outcomes.append([x for x in itertools.product(range(n + 1), repeat=d) if sum(x) == n])
    joint = np.zeros((q.shape[1], int(np.prod([len(o) for o in outcomes]))))
    for si in range(s):
        ql = pi[si] @ q
        px = np.ones(1)
        for e, n, outs in zip(ems, counts, outcomes):
            p = pi[si] @ e
            px = np.outer(px, [multinomial.pmf(x, n, p) for x in outs]).ravel()
        joint += np.outer(ql, px) / s
    pl, px = joint.sum(1, keepdims=True), joint.sum(0, keepdims=True)
    m = joint > 0
    return float(np.sum(joint[m] * np.log(joint[m] / (pl @ px)[m])))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_label_ig_equals_mutual_information_of_the_joint(seed):
    pi, ems, q, n = _instance(seed)
    assert exact_label_information_gain(pi, q, ems, n) == pytest.approx(_mi_by_joint(pi, q, ems, n), rel=1e-9, abs=1e-12)


def test_label_ig_bounds():
    pi, ems, q, n = _instance(3)
    cat = exact_information_gain(pi, ems, n)
    lab = exact_label_information_gain(pi, q, ems, n)
    assert 0 < lab < cat  # data processing: L depends on X only through s
    flat = np.full_like(q, 0.5)  # the label says nothing about the category
    assert exact_label_information_gain(pi, flat, ems, n) == pytest.approx(0.0, abs=1e-12)
    assert label_information_gain(pi, flat, ems, n, n_samples=500, random_state=0).value == pytest.approx(0.0, abs=1e-12)


def test_one_hot_rows_and_identity_labels_is_the_category_ig():
    rng = np.random.default_rng(4)
    pi, ems, _, n = _instance(4)
    pi1 = np.eye(4)[rng.integers(0, 4, 8)]
    assert exact_label_information_gain(pi1, np.eye(4), ems, n) == pytest.approx(exact_information_gain(pi1, ems, n))
    a = label_information_gain(pi1, np.eye(4), ems, n, n_samples=800, random_state=5)
    b = information_gain(pi1, ems, n, n_samples=800, random_state=5)
    assert a.value == pytest.approx(b.value, rel=1e-10)
    assert a.stderr == pytest.approx(b.stderr, rel=1e-8)


@pytest.mark.parametrize("seed", [0, 1])
def test_monte_carlo_matches_exact_within_its_standard_error(seed):
    pi, ems, q, n = _instance(seed)
    exact = exact_label_information_gain(pi, q, ems, n)
    for rs in range(5):
        est = label_information_gain(pi, q, ems, n, n_samples=4000, random_state=rs)
        assert abs(est.value - exact) < 4 * est.stderr


def test_standard_error_matches_the_spread_over_seeds():
    pi, ems, q, n = _instance(0)
    runs = [label_information_gain(pi, q, ems, n, n_samples=400, random_state=s) for s in range(200)]
    sd = np.std([r.value for r in runs], ddof=1)
    se = np.mean([r.stderr for r in runs])
    # the sd of 200 values is known to about 1/sqrt(2 * 199) = 5%: 3 of those either way
    assert 0.85 < se / sd < 1.15


def _reference_log_space(pi, q, ems, n, n_samples, seed):
    """The estimator computed entirely in log space from the same draws (no shifts, no fallback)."""
    dr, _ = _prepare(pi, ems, n, n_samples, seed)
    k = dr.n_samples
    la = dr.x[:k] @ dr.lt
    qu = dr.theta @ q
    qu /= qu.sum(1, keepdims=True)
    with np.errstate(divide="ignore"):
        log_q = np.log(qu)
    log_pl = np.log(dr.w @ qu)
    log_d = logsumexp(la, axis=1, b=dr.w)
    log_n = logsumexp(la[:, :, None] + log_q[None, :, :], axis=1, b=dr.w[None, :, None])
    qi = qu[dr.own]
    with np.errstate(invalid="ignore"):
        h = np.sum(np.where(qi > 0, qi * (log_n - log_pl), 0.0), axis=1) - log_d
    return float(h.mean())


def test_underflow_of_a_label_likelihood_is_handled_in_log_space():
    # very different rows seen through 2,000 features, labels almost tied to rows: for a draw of row 0 the
    # likelihood of label 1 is ~1e-300 of the best row's, below what the shifted exponentials can hold
    rng = np.random.default_rng(7)
    pi = np.eye(3)
    ems = [rng.dirichlet(np.full(20, 0.3), size=3)]
    q = np.array([[1 - 1e-300, 1e-300], [0.0, 1.0], [0.5, 0.5]])
    est = label_information_gain(pi, q, ems, [2000], n_samples=300, random_state=1)
    ref = _reference_log_space(pi, q, ems, [2000], 300, 1)
    assert np.isfinite(est.value) and np.isfinite(est.stderr)
    assert est.value == pytest.approx(ref, rel=1e-9)


def test_label_ig_is_reproducible_and_validates():
    pi, ems, q, n = _instance(0)
    a = label_information_gain(pi, q, ems, n, n_samples=300, random_state=11)
    b = label_information_gain(pi, q, ems, n, n_samples=300, random_state=np.random.default_rng(11))
    assert a == b
    with pytest.raises(InputError, match="label_prob"):
        label_information_gain(pi, q[:3], ems, n)
    with pytest.raises(InputError, match="label_prob"):
        label_information_gain(pi, q * 2, ems, n)


# ------------------------------------------------------------------------------------------- label_table

def test_label_table_counts_the_training_posteriors(small_model, small_data):
    t = label_table(small_model, smoothing=0.0)
    lab = small_data.labels
    post = small_model.category_posterior_
    values = np.unique(lab)
    assert np.array_equal(t.labels, values)
    expect = np.stack([post[lab == v].sum(0) for v in values], axis=1)
    expect /= expect.sum(1, keepdims=True)
    assert np.allclose(t.prob[:-1], expect)
    assert np.allclose(t.prob[-1], np.bincount(lab) / lab.size)  # a new category: the overall frequencies
    s = label_table(small_model, smoothing=2.0)
    freq = np.bincount(lab) / lab.size
    raw = np.stack([post[lab == v].sum(0) for v in values], axis=1)
    assert np.allclose(s.prob[:-1], (raw + 2.0 * freq) / (raw.sum(1, keepdims=True) + 2.0))


def test_label_posterior_of_training_objects_follows_their_categories(small_model, small_data):
    # recognising a training object (all modalities) recovers its training category, and the label posterior
    # then names the label that category holds most of; 17 categories for 21 classes bound the accuracy by 0.76
    t = label_table(small_model)
    ap = ModelPerception(small_model, settings=RecognitionSettings(n_samples=200), random_state=0)
    js = range(0, small_data.n_objects, 3)
    pred = [t.predict(ap.recognize(small_data.observation(j), random_state=j)) for j in js]
    by_category = [t.labels[np.argmax(t.prob[small_model.training_argmax_[j]])] for j in js]
    assert np.mean(np.equal(pred, by_category)) >= 0.9
    assert np.mean(np.equal(pred, small_data.labels[list(js)])) >= 0.6


def test_label_table_errors(small_model):
    with pytest.raises(InputError, match="one integer label per training object"):
        label_table(small_model, labels=[0, 1])
    with pytest.raises(InputError, match="no training object has a label"):
        label_table(small_model, labels=np.full(len(small_model.object_ids_), -1))
    with pytest.raises(InputError, match="length"):
        label_table(small_model).posterior(np.ones(3) / 3)


def test_active_perception_label_target(small_model, small_data):
    obs = small_data.observation(0, ["m1"])
    ap = ModelPerception(small_model, settings=RecognitionSettings(n_samples=400, target="labels"), random_state=0)
    rec = ap.recognize(obs, random_state=1)
    got = ap.set_gain(rec, ["m2"], random_state=3)
    em = [small_model.emissions_["m2"]]
    want = label_information_gain(rec.samples, ap.label_table.prob, em, [ap.features["m2"]], n_samples=None,
                                  random_state=3, n_batches=5 * rec.n_chains)
    assert got == want
    cat = ModelPerception(small_model, settings=RecognitionSettings(n_samples=400), random_state=0).set_gain(rec, ["m2"], random_state=3)
    assert got.value <= cat.value + 3 * np.hypot(got.stderr, cat.stderr)
    with pytest.raises(InputError, match="target"):
        ModelPerception(small_model, settings=RecognitionSettings(target="label"))


def test_label_target_needs_labels(small_model):
    import copy

    m = copy.copy(small_model)
    m.training_labels_ = None
    with pytest.raises(InputError, match="labels.csv"):
        ModelPerception(m, settings=RecognitionSettings(target="labels"))


def test_label_target_through_session_and_evaluate(small_model, small_data):
    from mhdp.protocol import evaluate
    from mhdp.session import Session

    obs = small_data.observation(5, ["m1"])
    lab = Session(small_model, obs, settings=RecognitionSettings(n_samples=400, target="labels"), random_state=2, mc=None).suggest()
    cat = Session(small_model, obs, settings=RecognitionSettings(n_samples=400), random_state=2, mc=None).suggest()
    for a in cat.gains:  # 21 labels seen through 17 categories: less to learn about the label than the category
        assert lab.gains[a].value < cat.gains[a].value
    s = Session(small_model, obs, settings=RecognitionSettings(n_samples=200, target="labels"), random_state=2, mc=None)
    s.suggest()
    back = Session.from_json(small_model, s.to_json())
    assert back.perceiver.settings.target == "labels"
    assert {a: e.value for a, e in back.suggest().gains.items()} == {a: e.value for a, e in s.suggest().gains.items()}
    r1 = evaluate(small_model, small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=200, target="labels"), objects=[0, 7], mc=None)
    r0 = evaluate(small_model, small_data, ["m1"], ["greedy"], settings=RecognitionSettings(n_samples=200), objects=[0, 7], mc=None)
    for g1, g0 in zip(r1["greedy"].gains, r0["greedy"].gains):  # the first step's gains, per object
        assert all(g1[0][a] < g0[0][a] for a in g0[0])


def test_estimates_do_not_depend_on_the_blas_thread_count():
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    rows = rng.dirichlet(np.full(8, 0.5), size=1000)
    pi = np.repeat(rows, 5, axis=0)
    ems = [rng.dirichlet(np.full(300, 0.5), size=8)]
    q = rng.dirichlet(np.full(10, 0.3), size=8)
    runs = []
    for n_threads in (1, 2):
        with threadpool_limits(limits=n_threads, user_api="blas"):
            runs.append((label_information_gain(pi, q, ems, [50], n_samples=None, random_state=0),
                         information_gain(pi, ems, [50], n_samples=None, random_state=0)))
    assert runs[0] == runs[1]  # bit for bit (the mixture products' rounding changed with BLAS threads)


def test_session_label_posterior(small_model, small_data):
    from mhdp.ensemble import fit_ensemble
    from mhdp.session import Session

    obs = small_data.observation(9)
    s = Session(small_model, obs, settings=RecognitionSettings(n_samples=200), random_state=0, mc=None)
    lp = s.label_posterior
    table = label_table(small_model)
    assert list(lp) == list(table.labels) and sum(lp.values()) == pytest.approx(1.0)
    assert np.allclose(list(lp.values()), table.posterior(s.recognition))
    models = fit_ensemble(small_data, 2, random_state=0, n_iter=30, split_merge=0)
    e = Session(models, obs, settings=RecognitionSettings(n_samples=200), random_state=0, mc=None)
    each = [label_table(m).posterior(p) for m, p in zip(models, e.posteriors)]
    assert np.allclose(list(e.label_posterior.values()), np.mean(each, axis=0))


def test_loo_label_scores_match_tables_built_without_each_object(small_model, small_data):
    # the reference: for each object, label_table with that object's label hidden (-1), read at its own label
    lab = np.asarray(small_data.labels).copy()
    lab[::5] = -1  # some unlabelled objects, which take no part
    lab[1] = 99  # a label held by one object: without it, its cell is empty
    post = small_model.category_posterior_
    grid = (0.0, 0.1, 1.0, 10.0)
    got = loo_label_scores(small_model, lab, grid=grid)
    for i, s in enumerate(grid):
        want = 0.0
        for j in np.flatnonzero(lab >= 0):
            hidden = lab.copy()
            hidden[j] = -1
            t = label_table(small_model, hidden, smoothing=s)
            cell = np.flatnonzero(t.labels == lab[j])
            p = float(post[j] @ t.prob[:-1, cell[0]]) if cell.size else 0.0
            want += np.log(max(p, 1e-300))
        assert got[i] == pytest.approx(want, rel=1e-9, abs=1e-9)


def test_label_table_loo_picks_the_best_smoothing(small_model, small_data):
    scores = loo_label_scores(small_model)
    t = label_table(small_model)  # the default: "loo"
    assert t.smoothing == SMOOTHING_GRID[int(np.argmax(scores))]
    assert np.allclose(t.prob, label_table(small_model, smoothing=t.smoothing).prob)
    with pytest.raises(InputError, match="'loo'"):
        label_table(small_model, smoothing="best")


# ------------------------------------------------------------------------------------------- label_evidence

def _sequence_log_evidence(x, groups, alpha):
    """Independent reference: per group, scipy's Dirichlet-multinomial pmf of the pooled counts, less the multinomial
    coefficient (the pmf counts every order of the features; the model scores one sequence)."""
    from scipy.special import gammaln
    from scipy.stats import dirichlet_multinomial

    total = 0.0
    for g in np.unique(groups):
        n = x[groups == g].sum(axis=0).astype(np.int64)
        N = int(n.sum())
        coef = gammaln(N + 1) - gammaln(n + 1).sum()
        total += dirichlet_multinomial.logpmf(n, np.full(n.size, alpha), N) - coef
    return total


def test_label_evidence_against_scipy_and_its_invariants(small_model, small_data):
    lab = np.asarray(small_data.labels).copy()
    ev = label_evidence(small_model)
    assert list(ev) == list(small_model.modalities_)
    fit = small_model.training_argmax_
    for m in small_model.modalities_:
        x = small_model.training_counts_[m]
        a = small_model.alpha0_[m] / small_model.weights_[m]
        want = _sequence_log_evidence(x, lab, a) - _sequence_log_evidence(x, fit, a)
        assert ev[m] == pytest.approx(want, rel=1e-9, abs=1e-6)
    # the fitted partition as labels: no preference; renaming the labels changes nothing
    assert all(abs(v) < 1e-9 for v in label_evidence(small_model, fit.astype(np.int64)).values())
    renamed = label_evidence(small_model, (lab * 7 + 3).astype(np.int64))
    assert all(renamed[m] == pytest.approx(ev[m], abs=1e-9) for m in ev)
    # labels shuffled at random fit every modality worse than the categories found
    rng = np.random.default_rng(0)
    shuffled = label_evidence(small_model, rng.permutation(lab))
    assert all(v < 0 for v in shuffled.values()) and sum(shuffled.values()) < -1000
    # unlabelled objects take no part
    part = lab.copy()
    part[::3] = -1
    keep = part >= 0
    x = small_model.training_counts_["m1"][keep]
    a = small_model.alpha0_["m1"] / small_model.weights_["m1"]
    want = _sequence_log_evidence(x, part[keep], a) - _sequence_log_evidence(x, fit[keep], a)
    assert label_evidence(small_model, part)["m1"] == pytest.approx(want, rel=1e-9, abs=1e-6)
    with pytest.raises(InputError, match="no training object has a label"):
        label_evidence(small_model, np.full(lab.size, -1))
