"""Modalities made of several variables (MHDP(variables=...)): one categorical per variable.

The reference is an independent code path: the same data with each variable
given as a modality of its own (and an action grouping them), which the
ordinary sampler, recognition and information gain handle. A model with
``variables`` must be the same model, bit for bit.
"""
import json

import numpy as np
import pytest
from scipy.special import gammaln
from sklearn.metrics import adjusted_rand_score

from mhdp._balance import one_per_variable, variable_rows
from mhdp.active import ModelPerception, RecognitionSettings
from mhdp.data import Dataset, load_dataset
from mhdp.errors import InputError
from mhdp.labels import label_evidence
from mhdp.model import MHDP
from mhdp.representation import Representation


def _quantile_like(rng, n_obj, V, b, labels=None, sharp=0.3):
    """One feature per variable: each object picks one of ``b`` bins per variable (class-dependent if labelled)."""
    labels = np.zeros(n_obj, dtype=int) if labels is None else labels
    probs = rng.dirichlet(np.full(b, sharp), size=(labels.max() + 1, V))
    x = np.zeros((n_obj, V * b), dtype=np.int64)
    for j, k in enumerate(labels):
        for v in range(V):
            x[j, v * b + rng.choice(b, p=probs[k, v])] = 1
    return x


def _data(seed=0, n=8, K=3):
    rng = np.random.default_rng(seed)
    y = np.repeat(np.arange(K), n)
    q = _quantile_like(rng, y.size, 6, 4, y)              # 6 variables of 4 bins
    r = _quantile_like(rng, y.size, 3, 5, y)              # 3 variables of 5 bins
    h = rng.multinomial(30, rng.dirichlet(np.ones(7), size=K)[y].mean(axis=0), size=y.size)  # a histogram
    return Dataset(("q", "h", "r"), {"q": q, "h": h.astype(np.int64), "r": r}, None, y)


def _split(ds, variables):
    """The reference: every variable a modality of its own, an action per original modality."""
    mods, counts, actions = [], {}, {}
    for m in ds.modalities:
        c = ds.counts[m]
        v = variables.get(m)
        if not v:
            mods.append(m)
            counts[m] = c
            actions[m] = (m,)
            continue
        b = c.shape[1] // v
        names = [f"{m}.{i}" for i in range(v)]
        for i, name in enumerate(names):
            counts[name] = c[:, i * b:(i + 1) * b]
        mods += names
        actions[m] = tuple(names)
    return Dataset(tuple(mods), counts, ds.object_ids, ds.labels, actions=actions)


def _split_obs(obs, variables, dims):
    out = {}
    for m, c in obs.items():
        v = variables.get(m)
        if not v:
            out[m] = c
            continue
        b = dims[m] // v
        out.update({f"{m}.{i}": c[i * b:(i + 1) * b] for i in range(v)})
    return out


# ------------------------------------------------------------------ detection
def test_one_per_variable_detects_quantile_bins_and_nothing_else():
    rng = np.random.default_rng(0)
    x = _quantile_like(rng, 10, 6, 4)
    assert one_per_variable(x) == 6
    assert one_per_variable(np.vstack([x, np.zeros((1, 24), np.int64)])) == 6   # unobserved rows are left out
    bad = x.copy()
    bad[0, :4] = [1, 1, 0, 0]   # two features in one variable, none in another
    bad[0, 4:8] = 0
    assert one_per_variable(bad) is None
    assert one_per_variable(x[:1]) is None                                       # one object proves nothing
    assert one_per_variable(rng.multinomial(6, np.ones(24) / 24, size=10)) is None  # a bag of features
    assert one_per_variable(x[:, :22]) is None                                   # 22 bins are not 6 equal blocks
    one_bin = np.zeros((5, 6), np.int64)
    one_bin[:, :] = 1
    assert one_per_variable(one_bin) is None                                     # blocks of one bin: nothing to model
    assert one_per_variable(np.eye(4, dtype=np.int64)[[0, 1, 2, 3, 1]]) is None  # one feature per object: V = 1


def test_one_per_variable_with_missing_measurements_and_the_chance_guard():
    from mhdp.bof import QuantileBins

    rng = np.random.default_rng(3)
    x = rng.normal(size=(30, 4))
    x[rng.random(x.shape) < 0.2] = np.nan                      # measurements missing at random
    h = QuantileBins(5, allow_missing=True).fit(x).transform(x)
    assert (h.sum(axis=1) < 4).any()
    assert one_per_variable(h) == 4                             # missing measurements are no features
    # two variables: one feature per block happens by chance half the time, so 20 complete objects are needed
    two = _quantile_like(rng, 19, 2, 3)
    assert one_per_variable(two) is None
    assert one_per_variable(np.vstack([two, two[:1]])) == 2
    # exchangeable draws with as many features as blocks: not claimed
    bof = rng.multinomial(3, np.ones(9) / 9, size=40)
    assert one_per_variable(bof) is None


def test_variable_rows():
    a = np.arange(12).reshape(2, 6)
    assert variable_rows(a, None) is a
    assert variable_rows(a, 3).tolist() == [[0, 1], [2, 3], [4, 5], [6, 7], [8, 9], [10, 11]]


# ------------------------------------------------------ the same model as the reference
def test_variables_model_is_the_split_model_bit_for_bit():
    ds = _data()
    model = MHDP(n_iter=30, random_state=3).fit(ds)
    assert model.variables_ == {"q": 6, "h": None, "r": 3}
    ref = MHDP(n_iter=30, random_state=3).fit(_split(ds, model.variables_))
    assert all(v is None for v in ref.variables_.values())
    np.testing.assert_array_equal(model.category_counts_, ref.category_counts_)
    np.testing.assert_array_equal(model.category_posterior_, ref.category_posterior_)
    np.testing.assert_array_equal(model.log_joint_, ref.log_joint_)
    theta = np.concatenate([model.emissions_[m] for m in model.modalities_], axis=1)
    theta_ref = np.concatenate([ref.emissions_[m] for m in ref.modalities_], axis=1)
    np.testing.assert_array_equal(theta, theta_ref)
    # recognition and the information gain of every action
    obs = {m: ds.counts[m][4] for m in ds.modalities}
    sobs = _split_obs(obs, model.variables_, model.dims_)
    r = model.recognize(obs, 400, random_state=5)
    r_ref = ref.recognize(sobs, 400, random_state=5)
    np.testing.assert_array_equal(r.samples, r_ref.samples)
    ap = ModelPerception(model, settings=RecognitionSettings(n_samples=400, calibrate=False), random_state=0)
    ap_ref = ModelPerception(ref, actions=_split(ds, model.variables_).actions, settings=RecognitionSettings(n_samples=400, calibrate=False), random_state=0)
    r0 = ap.recognize({"h": obs["h"]}, random_state=7)
    r0_ref = ap_ref.recognize({"h": obs["h"]}, random_state=7)
    for action in ("q", "r"):
        g = ap.set_gain(r0, [action], random_state=11)
        g_ref = ap_ref.set_gain(r0_ref, [action], random_state=11)
        assert g.value == g_ref.value and g.stderr == g_ref.stderr
    # the label evidence of a modality is the sum over its variables'
    ev, ev_ref = label_evidence(model), label_evidence(ref)
    assert ev["q"] == pytest.approx(sum(ev_ref[f"q.{i}"] for i in range(6)), abs=1e-8)
    assert ev["h"] == pytest.approx(ev_ref["h"], abs=1e-10)


def test_emissions_are_normalised_per_variable():
    ds = _data(1)
    model = MHDP(n_iter=10, random_state=0).fit(ds)
    C = model.n_categories_
    e = model.emissions_["q"].reshape(C + 1, 6, 4)
    np.testing.assert_allclose(e.sum(axis=2), 1.0, rtol=1e-12)
    np.testing.assert_allclose(e[C], 0.25)                       # a new category: uniform over each variable's bins
    np.testing.assert_allclose(model.emissions_["h"].sum(axis=1), 1.0, rtol=1e-12)
    parts = model.emission_blocks("q")
    assert len(parts) == 6 and all(p.shape == (C + 1, 4) and n == 1 for p, n in parts)
    assert [n for _, n in model.emission_blocks("h")] == [model.n_features("h")]
    x = model.sample_modality({"h": ds.counts["h"][0]}, "q", random_state=0, n_samples=50)
    assert x.reshape(6, 4).sum(axis=1).tolist() == [1] * 6     # one feature per variable


def test_the_merge_term_of_one_categorical_per_modality():
    """With one categorical over all V b bins, pooling two groups gains the Dirichlet-multinomial term of the
    variables' totals (each group of n objects has n features in every variable), which the model of one
    categorical per variable does not have. Checked against the closed form."""
    rng = np.random.default_rng(2)
    V, b, a0, n = 76, 4, 2.0, 20   # the size of the mfeat benchmark's `fou` view and category
    x = _quantile_like(rng, 2 * n, V, b)

    def evidence(rows, per_variable):
        pooled = rows.sum(axis=0, keepdims=True).astype(float)
        p = variable_rows(pooled, V if per_variable else None)
        d = p.shape[1]
        return float(np.sum(gammaln(d * a0) - gammaln(d * a0 + p.sum(axis=1))) + np.sum(gammaln(p + a0) - gammaln(a0)))

    def merge_gain(per_variable):
        return evidence(x, per_variable) - evidence(x[:n], per_variable) - evidence(x[n:], per_variable)

    def totals(m):  # the log probability of m features in each of the V variables, under Dirichlet(b a0) over them
        A = b * a0
        return gammaln(V * A) - gammaln(V * A + V * m) + V * (gammaln(A + m) - gammaln(A))

    assert merge_gain(False) - merge_gain(True) == pytest.approx(totals(2 * n) - 2 * totals(n), rel=1e-9)
    assert totals(2 * n) - 2 * totals(n) > 20.0                  # a real bias towards merging (27 nats here)


def test_planted_classes_of_many_variables_are_kept_apart():
    """Planted classes over 120 quantile-like variables: one categorical per modality merges them (the term
    above), one per variable keeps them apart (same seeds, same sweeps)."""
    def make(seed, K=4, n=12, V=120, b=4, conc=0.8):
        rng = np.random.default_rng(seed)
        base = rng.dirichlet(np.ones(b), size=V)
        cls = [np.array([rng.dirichlet(conc * b * base[v] + 0.1) for v in range(V)]) for _ in range(K)]
        y = np.repeat(np.arange(K), n)
        x = np.zeros((K * n, V * b), np.int64)
        for j, k in enumerate(y):
            for v in range(V):
                x[j, v * b + rng.choice(b, p=cls[k][v])] = 1
        return Dataset(("q",), {"q": x}, None, y), y

    aris = {None: [], "auto": []}
    cats = {None: [], "auto": []}
    for seed in range(8):
        ds, y = make(seed)
        for v in aris:
            m = MHDP(n_iter=60, random_state=seed, representation=Representation(variables=v)).fit(ds)
            assert m.variables_["q"] == (120 if v == "auto" else None)
            aris[v].append(adjusted_rand_score(y, m.training_argmax_))
            cats[v].append(m.n_categories_)
    assert np.mean(aris["auto"]) >= np.mean(aris[None]) + 0.3
    assert np.mean(aris["auto"]) >= 0.6
    assert np.mean(cats["auto"]) > np.mean(cats[None])


# ------------------------------------------------------------------ settings
def test_variables_settings_and_errors(tmp_path):
    ds = _data()
    assert MHDP(n_iter=5, random_state=0, representation=Representation(variables=None)).fit(ds).variables_ == {"q": None, "h": None, "r": None}
    m = MHDP(n_iter=5, random_state=0, representation=Representation(variables={"q": 1})).fit(ds)
    assert m.variables_ == {"q": None, "h": None, "r": 3}
    m = MHDP(n_iter=5, random_state=0, representation=Representation(variables={"q": 2, "r": None})).fit(ds)   # 2 variables of 12 bins: allowed
    assert m.variables_ == {"q": 2, "h": None, "r": None}
    with pytest.raises(InputError, match="5 variables do not divide its 24 bins"):
        MHDP(n_iter=5, representation=Representation(variables={"q": 5})).fit(ds)
    with pytest.raises(InputError, match="unknown modalities"):
        MHDP(n_iter=5, representation=Representation(variables={"zz": 2})).fit(ds)
    with pytest.raises(InputError, match="variables must be"):
        MHDP(n_iter=5, representation=Representation(variables="yes")).fit(ds)
    with pytest.raises(InputError, match="cannot be resampled"):
        MHDP(n_iter=5, representation=Representation(variables={"q": 6}, resample={"q": 3})).fit(ds)
    # auto leaves a resampled modality alone
    assert MHDP(n_iter=5, random_state=0, representation=Representation(resample={"q": 3})).fit(ds).variables_["q"] is None
    with pytest.raises(InputError, match="cannot be scaled"):
        MHDP(n_iter=5, representation=Representation(balance={"q": 3})).fit(ds)
    # modalities.toml
    d = tmp_path / "data"
    d.mkdir()
    for mod in ds.modalities:
        np.savetxt(d / f"{mod}.csv", ds.counts[mod], fmt="%d", delimiter=",")
    (d / "modalities.toml").write_text("[q]\nvariables = 3\n")
    loaded = load_dataset(d)
    assert MHDP(n_iter=5, random_state=0).fit(loaded).variables_ == {"q": 3, "h": None, "r": 3}
    (d / "modalities.toml").write_text("[q]\nvariables = 0\n")
    with pytest.raises(InputError, match="variables"):
        load_dataset(d)


def test_balance_leaves_variables_whole_and_counts_them_in_the_median():
    rng = np.random.default_rng(4)
    y = np.repeat([0, 1], 6)
    q = _quantile_like(rng, 12, 8, 4, y)
    big = rng.multinomial(2000, np.ones(10) / 10, size=12)
    ds = Dataset(("q", "big"), {"q": q, "big": big}, None, y)
    from mhdp._balance import balance_targets

    m = MHDP(n_iter=5, random_state=0).fit(ds)
    assert m.balance_["q"] is None and m.balance_rule_ == "dispersion"
    # the median of the two sizes, q's included, is the floor "dispersion" starts from
    assert balance_targets(ds.counts) == {"big": round(np.median([8, 2000]))}
    assert m.balance_["big"] is None or m.balance_["big"] >= round(np.median([8, 2000]))


def test_save_load_keeps_variables(tmp_path):
    ds = _data()
    model = MHDP(n_iter=10, random_state=0, representation="dispersion").fit(ds)
    path = model.save(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
    assert meta["representation"]["variables"] == {"q": 6, "h": None, "r": 3}
    assert MHDP.load(path).balance_rule_ == model.balance_rule_
    back = MHDP.load(path)
    assert back.variables_ == model.variables_
    obs = {"q": ds.counts["q"][0], "h": ds.counts["h"][0]}
    np.testing.assert_array_equal(back.recognize(obs, 200, random_state=1).samples,
                                  model.recognize(obs, 200, random_state=1).samples)
    plain = MHDP.paper(n_iter=10, random_state=0).fit(ds).save(tmp_path / "p.npz")
    with np.load(plain, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
    assert meta["representation"]["variables"] == {"q": None, "h": None, "r": None}  # written in full


@pytest.mark.parametrize("bad", [{"q": 5}, {"q": 1}, {"q": "6"}, ["q"]])
def test_load_refuses_bad_variables(tmp_path, bad):
    from mhdp.errors import ModelFileError

    ds = _data()
    path = MHDP(n_iter=5, random_state=0).fit(ds).save(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays.pop("meta")))
    rep = meta["representation"]
    rep["variables"] = bad if isinstance(bad, list) else {**rep["variables"], **bad}
    np.savez(tmp_path / "bad.npz", meta=np.array(json.dumps(meta)), **arrays)
    with pytest.raises(ModelFileError):
        MHDP.load(tmp_path / "bad.npz")


# ------------------------------------------------------------------ QuantileBins
def test_quantile_bins_one_feature_per_variable():
    from mhdp.bof import QuantileBins

    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 5))
    x[:, 4] = np.round(x[:, 4])  # ties: fewer distinct quantiles
    enc = QuantileBins(4).fit(x)
    assert enc.edges_.shape == (5, 3) and enc.n_variables_ == 5
    h = enc.transform(x)
    assert h.shape == (40, 20) and h.dtype == np.int64
    assert (h.reshape(40, 5, 4).sum(axis=2) == 1).all()
    # each bin holds its quarter of the training objects (continuous variables)
    assert (h.reshape(40, 5, 4)[:, :4].sum(axis=0) == 10).all()
    # a value's bin is decided by the training edges alone
    new = np.array([[-100.0, 0.0, 100.0, x[0, 3], 0.0]])
    b = enc.transform(new).reshape(5, 4).argmax(axis=1)
    assert b[0] == 0 and b[2] == 3 and b[3] == h.reshape(40, 5, 4)[0, 3].argmax()
    assert one_per_variable(h) == 5
    # stored as a plain array and rebuilt
    np.testing.assert_array_equal(QuantileBins.from_edges(enc.edges_).transform(x), h)


def test_quantile_bins_bad_input():
    from mhdp.bof import QuantileBins
    from mhdp.errors import DataError

    x = np.random.default_rng(1).normal(size=(10, 3))
    with pytest.raises(InputError, match="at least 2"):
        QuantileBins(1).fit(x)
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DataError, match=r"row 4.*variable 1.*not a finite number"):
        QuantileBins(4).fit(bad)
    enc = QuantileBins(4, allow_missing=True).fit(bad)
    h = enc.transform(bad).reshape(10, 3, 4)
    assert h[3, 1].sum() == 0 and h.sum() == 29
    with pytest.raises(DataError, match="expected 3 variables"):
        QuantileBins(4).fit(x).transform(x[:, :2])
    with pytest.raises(DataError, match="at least 2 objects"):
        QuantileBins(4).fit(x[:1])
    with pytest.raises(DataError, match="shape"):
        QuantileBins(4).fit(np.zeros(5))
    with pytest.raises(InputError, match="non-decreasing"):
        QuantileBins.from_edges([[1.0, 0.0]])


# ------------------------------------------------------------------ through the protocol and a session
def test_protocol_and_session_with_variables():
    """evaluate and a Session run on a model with variables make the same choices (the protocol's recognitions
    are seeded by the set of modalities, so they are not those of the split data's model, only its law)."""
    from mhdp.protocol import evaluate
    from mhdp.session import Session

    ds = _data(5)
    model = MHDP(n_iter=20, random_state=1).fit(ds)
    assert model.variables_["q"] == 6
    r = evaluate(model, ds, ["h"], ["greedy", "lazy", "random"], settings=RecognitionSettings(n_samples=300), objects=[0, 4, 9], random_state=2,
                 reference="labels")
    for meth in ("greedy", "lazy", "random"):
        assert all(sorted(seq) == ["q", "r"] for seq in r[meth].sequences)
        kl = np.asarray(r[meth].kl)
        assert np.all(np.isfinite(kl)) and kl[-1] == pytest.approx(0.0, abs=1e-12)  # mean KL per step
    full = ds.observation(4)
    s = Session(model, {"h": full["h"]}, method="greedy", settings=RecognitionSettings(n_samples=300), random_state=r.object_seeds[0][1])
    seq = []
    while True:
        sug = s.suggest()
        if sug.action is None:
            break
        s.observe(sug.action, {sug.action: full[sug.action]})
        seq.append(sug.action)
    assert seq == r["greedy"].sequences[1]
    np.testing.assert_allclose(s.posterior, r.full_posterior[1])
