"""Likelihood temperatures (MHDP(temper=...), mhdp.labels.fit_temperature).

Checks: the flattening itself; that a temperature changes the emissions used for recognition and the
information gain and nothing of the fit; the leave-one-out score's per-object log-likelihoods against a plain
loop over objects and categories; recovery of a planted redundancy (one measurement copied five times is
counted down, five independent ones are not); files, CLI and errors.
"""
import json

import numpy as np
import pytest

from mhdp.labels import temper_emissions
from mhdp.active import ModelPerception, RecognitionSettings
from mhdp.cli import main
from conftest import write_generic
from mhdp.data import Dataset
from mhdp.errors import InputError, ModelFileError
from mhdp.labels import TEMPER_GRID, _loo_view_loglik, fit_temperature
from mhdp.model import MHDP


def _planted(seed, n_obj=120, V=5, b=4):
    """Two labels; ``ind``: V independent measurements; ``dup``: one measurement copied V times (quantile-like)."""
    rng = np.random.default_rng(seed)
    y = rng.integers(0, 2, n_obj)
    p = np.array([[0.4, 0.3, 0.2, 0.1], [0.1, 0.2, 0.3, 0.4]])

    def measure():
        return np.array([rng.choice(b, p=p[k]) for k in y])

    ind = np.zeros((n_obj, V * b), dtype=np.int64)
    dup = np.zeros((n_obj, V * b), dtype=np.int64)
    one = measure()
    for v in range(V):
        ind[np.arange(n_obj), v * b + measure()] = 1
        dup[np.arange(n_obj), v * b + one] = 1
    h = rng.multinomial(30, [0.25] * 4, size=n_obj)  # an ordinary histogram modality, uninformative
    return Dataset(("ind", "dup", "h"), {"ind": ind, "dup": dup, "h": h}, [f"o{j}" for j in range(n_obj)], y)


def test_temper_emissions_flattens_each_categorical():
    rng = np.random.default_rng(0)
    e = np.hstack([rng.dirichlet(np.ones(4), size=3), rng.dirichlet(np.ones(4), size=3)])  # 2 variables of 4 bins
    e = np.vstack([e, np.full((1, 8), 0.25)])  # the new category
    np.testing.assert_array_equal(temper_emissions(e, 1.0, 2), e)
    t = temper_emissions(e, 0.3, 2)
    np.testing.assert_allclose(t.reshape(4, 2, 4).sum(axis=2), 1.0)
    np.testing.assert_allclose(t[3], 0.25)  # uniform stays uniform
    # each block: proportional to e ** 0.3, the same order, flatter (higher entropy)
    for blk in (slice(0, 4), slice(4, 8)):
        np.testing.assert_allclose(t[:3, blk], e[:3, blk] ** 0.3 / (e[:3, blk] ** 0.3).sum(axis=1, keepdims=True))
        assert (np.argsort(t[:3, blk], axis=1) == np.argsort(e[:3, blk], axis=1)).all()
        ent = lambda a: -(a * np.log(a)).sum(axis=1)  # noqa: E731
        assert (ent(t[:3, blk]) > ent(e[:3, blk])).all()
    # one categorical over all bins: normalised over the whole row
    np.testing.assert_allclose(temper_emissions(e[:, :4], 0.5).sum(axis=1), 1.0)


def test_temper_leaves_the_fit_alone_and_flattens_what_recognition_and_the_gain_use():
    ds = _planted(0)
    plain = MHDP(n_iter=20, random_state=3).fit(ds)
    hot = MHDP(n_iter=20, random_state=3).fit(ds).temper({"dup": 0.2})
    assert plain.temper_ == {"ind": 1.0, "dup": 1.0, "h": 1.0}
    assert hot.temper_ == {"ind": 1.0, "dup": 0.2, "h": 1.0}
    np.testing.assert_array_equal(hot.category_counts_, plain.category_counts_)
    np.testing.assert_array_equal(hot.log_joint_, plain.log_joint_)
    for m in ("ind", "h"):
        np.testing.assert_array_equal(hot.emissions_[m], plain.emissions_[m])
    np.testing.assert_allclose(hot.emissions_["dup"], temper_emissions(plain.emissions_["dup"], 0.2, 5))
    # temper=1 for all is the untempered model, bit for bit
    same = MHDP(n_iter=20, random_state=3).fit(ds).temper(1.0)
    for m in ds.modalities:
        np.testing.assert_array_equal(same.emissions_[m], plain.emissions_[m])
    # recognition from the copied measurement is less sure, and its information gain smaller
    obs = {m: ds.counts[m][0] for m in ds.modalities}
    p_plain = plain.recognize({"dup": obs["dup"]}, 400, random_state=1).posterior
    p_hot = hot.recognize({"dup": obs["dup"]}, 400, random_state=1).posterior
    ent = lambda p: float(-(p[p > 0] * np.log(p[p > 0])).sum())  # noqa: E731
    assert ent(p_hot) > ent(p_plain)
    gains = []
    for model in (plain, hot):
        ap = ModelPerception(model, settings=RecognitionSettings(n_samples=400), random_state=0)
        rec = ap.recognize({"h": obs["h"]}, prepared=True, random_state=2)
        gains.append(ap.set_gain(rec, ["dup"], random_state=5).value)
    assert gains[1] < gains[0]


@pytest.mark.parametrize("weights", [None, {"h": 2.5}])
def test_loo_loglik_matches_a_loop_over_objects_and_categories(weights):
    ds = _planted(1, n_obj=30)
    model = MHDP(n_iter=10, random_state=0, weights=weights).fit(ds)
    known = np.ones(30, dtype=bool)
    taus = [1.0, 0.4]
    mods = list(model.modalities_)
    off = np.concatenate([[0], np.cumsum([model.dims_[m] for m in mods])])
    C = model.n_categories_
    for i, m in enumerate(mods):
        got = _loo_view_loglik(model, m, known, taus)
        v = model.variables_[m] or 1
        b = model.dims_[m] // v
        cnt = model.category_counts_[:, off[i]:off[i + 1]]
        for j in (0, 7, 29):
            x = model.training_counts_[m][j].astype(float)
            for k in range(C):
                share = model.weights_[m] * model.category_posterior_[j, k] * x  # a feature counts w^m
                loo = np.maximum(cnt[k] - share, 0.0) + model.alpha0_[m]
                for t, tau in enumerate(taus):
                    ll = 0.0
                    for blk in range(v):
                        th = loo[blk * b:(blk + 1) * b] / loo[blk * b:(blk + 1) * b].sum()
                        th = th**tau / (th**tau).sum()
                        ll += float(np.sum(x[blk * b:(blk + 1) * b] * np.log(th)))
                    assert got[t, j, k] == pytest.approx(ll, rel=1e-10, abs=1e-10)
            assert got[0, j, C] == pytest.approx(-np.log(b) * x.sum())


def test_fit_temperature_counts_a_copied_measurement_down():
    """One measurement copied five times is five times the evidence it is; five independent ones are not."""
    for seed in range(4):
        model = MHDP(n_iter=40, random_state=seed).fit(_planted(seed)).temper("labels")
        assert model.variables_["dup"] == 5 and model.variables_["ind"] == 5
        assert model.temper_["dup"] <= 0.3, (seed, model.temper_)
        assert model.temper_["ind"] >= 0.7, (seed, model.temper_)
        assert set(model.temper_.values()) <= set(TEMPER_GRID)
        # on these data the plain best score counts the copy down at least as far (the one-SE rule stops at the
        # largest tau within one standard error of it)
        assert fit_temperature(model, rule="best")["dup"] <= model.temper_["dup"]
        # the same as calling it on the untempered fit
        assert fit_temperature(MHDP(n_iter=40, random_state=seed).fit(_planted(seed))) == model.temper_


def test_fit_temperature_with_partial_or_uninformative_labels():
    ds = _planted(4, n_obj=60)
    model = MHDP(n_iter=20, random_state=0).fit(ds)
    part = np.array(ds.labels)
    part[::3] = -1  # a third unlabelled: left out of the score, still in the fit
    t = fit_temperature(model, labels=part)
    assert set(t) == set(ds.modalities) and all(0 < v <= 1 for v in t.values())
    # one label for everyone: no temperature changes the score, so every modality keeps 1
    assert fit_temperature(model, labels=np.zeros(60, dtype=np.int64)) == {m: 1.0 for m in ds.modalities}


def test_temper_errors():
    ds = _planted(0, n_obj=30)
    unlabelled = Dataset(ds.modalities, ds.counts, ds.object_ids, None)
    with pytest.raises(InputError, match="labels"):
        MHDP(n_iter=3).fit(unlabelled).temper("labels")
    model = MHDP(n_iter=3, random_state=0).fit(ds)
    before = {m: e.copy() for m, e in model.emissions_.items()}
    for bad, match in [("hot", "temperature must be"), (1.5, "temperature"), (0.0, "temperature"), ({"zzz": 0.5}, "zzz"),
                       ({"dup": 2.0}, "dup"), (True, "temperature")]:
        with pytest.raises(InputError, match=match):
            model.temper(bad)
    # a refused temperature leaves the model as it was
    assert model.temper_ == {m: 1.0 for m in ds.modalities}
    for m in ds.modalities:
        np.testing.assert_array_equal(model.emissions_[m], before[m])
    with pytest.raises(InputError):
        fit_temperature(model, grid=[1.0, 2.0])
    with pytest.raises(InputError, match="rule"):
        fit_temperature(model, rule="hottest")
    with pytest.raises(InputError, match="not fitted"):
        MHDP().temper(0.5)


def test_save_load_keeps_temperatures(tmp_path):
    ds = _planted(2, n_obj=40)
    model = MHDP(n_iter=10, random_state=0, representation="dispersion").fit(ds).temper({"dup": 0.25, "h": 0.5})
    path = model.save(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
    assert meta["temper"] == {"ind": 1.0, "dup": 0.25, "h": 0.5}
    back = MHDP.load(path)
    assert back.temper_ == model.temper_
    for m in ds.modalities:
        np.testing.assert_array_equal(back.emissions_[m], model.emissions_[m])
    obs = {m: ds.counts[m][3] for m in ds.modalities}
    np.testing.assert_array_equal(back.recognize(obs, 200, random_state=1).samples,
                                  model.recognize(obs, 200, random_state=1).samples)
    plain = MHDP(n_iter=10, random_state=0, representation="dispersion").fit(ds).save(tmp_path / "p.npz")
    with np.load(plain, allow_pickle=False) as f:
        meta_plain = json.loads(str(f["meta"]))
    assert meta_plain["temper"] == {"ind": 1.0, "dup": 1.0, "h": 1.0}  # written in full
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    for bad in ({"ind": 1.0, "dup": 0.0, "h": 0.5}, {"ind": 1.0, "dup": 1.5, "h": 0.5}, {"ind": 1.0}, [0.5]):
        m2 = dict(meta, temper=bad)
        np.savez(tmp_path / "bad.npz", **{**{k: v for k, v in arrays.items() if k != "meta"},
                                         "meta": np.array(json.dumps(m2))})
        with pytest.raises(ModelFileError):
            MHDP.load(tmp_path / "bad.npz")


def test_cli_fit_temper(tmp_path, capsys):
    d = write_generic(tmp_path / "d", _planted(0, n_obj=60))
    p = tmp_path / "m.npz"
    assert main(["fit", str(d), "-o", str(p), "--iterations", "20", "--temper", "labels", "-q"]) == 0
    assert MHDP.load(p).temper_["dup"] < 1.0
    assert main(["info", str(p)]) == 0
    assert "temper" in capsys.readouterr().out
    assert main(["info", str(p), "--json", str(tmp_path / "i.json")]) == 0
    assert json.loads((tmp_path / "i.json").read_text())["temper"] == MHDP.load(p).temper_
    assert main(["fit", str(d), "-o", str(p), "--iterations", "5", "--temper", "dup=0.5", "-q"]) == 0
    assert MHDP.load(p).temper_ == {"ind": 1.0, "dup": 0.5, "h": 1.0}
    assert main(["fit", str(d), "-o", str(p), "--iterations", "5", "--temper", "none", "-q"]) == 0
    assert MHDP.load(p).temper_ == {"ind": 1.0, "dup": 1.0, "h": 1.0}
    capsys.readouterr()
    assert main(["fit", str(d), "-o", str(p), "--iterations", "5", "--temper", "warm", "-q"]) == 2
    assert "--temper" in capsys.readouterr().err
    assert main(["fit", str(d), "-o", str(p), "--iterations", "5", "--temper", "3", "-q"]) == 2


def test_effective_features_ignore_the_temperature():
    """The calibration's N_eff measures the histograms' spread around the categories' means, untempered."""
    from mhdp.active import effective_features

    base = _planted(3, n_obj=60)
    rng = np.random.default_rng(0)
    means = np.array([[0.6, 0.2, 0.1, 0.1], [0.1, 0.1, 0.2, 0.6]])
    g = np.stack([rng.multinomial(200, rng.dirichlet(20 * means[k])) for k in base.labels])  # overdispersed counts
    ds = Dataset(base.modalities + ("g",), {**base.counts, "g": g}, base.object_ids, base.labels)
    plain = MHDP(n_iter=20, random_state=0).fit(ds)
    hot = MHDP(n_iter=20, random_state=0).fit(ds).temper({"g": 0.2})
    assert 1 < effective_features(plain)["g"] < 200
    assert effective_features(hot) == effective_features(plain)
    assert not np.allclose(hot.emissions_["g"], plain.emissions_["g"])
