"""Deterministic balancing of modalities and alpha0 from the data."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mhdp._balance import balance_targets, round_to_total


@given(st.lists(st.integers(0, 10**6), min_size=1, max_size=12), st.integers(1, 5000))
@settings(max_examples=200, deadline=None)
def test_round_to_total_is_the_nearest_histogram(row, n):
    row = np.array(row)
    out = round_to_total(row, n)
    if row.sum() == 0:
        assert out.sum() == 0
        return
    assert out.sum() == n and np.all(out >= 0)
    exact = row * n / row.sum()
    assert np.all(np.abs(out - exact) < 1.0)  # each bin within one of n * h / sum(h)
    assert np.array_equal(round_to_total(row, n), out)  # deterministic
    if row.sum() == n:
        assert np.array_equal(out, row)


def test_round_to_total_rows_and_down_only():
    h = np.array([[1, 1, 1], [0, 0, 0], [300, 100, 0], [1, 2, 0]])
    out = round_to_total(h, 10)
    assert out.sum(axis=1).tolist() == [10, 0, 10, 10]
    assert out[0].tolist() == [4, 3, 3]  # ties go to the lower bin
    assert out[2].tolist() == [8, 2, 0]  # an empty bin stays empty
    down = round_to_total(h, 10, up=False)
    assert down[0].tolist() == [1, 1, 1] and down[2].tolist() == [8, 2, 0]
    for r in range(4):  # rows independent of each other
        assert np.array_equal(round_to_total(h[r], 10), out[r])


def test_balance_targets_only_when_the_sizes_differ_wildly():
    same = {"a": np.full((3, 4), 5), "b": np.full((3, 2), 20)}
    assert balance_targets(same) == {}  # 20 vs 40 features: comparable
    wild = {"a": np.full((3, 4), 5), "b": np.full((3, 2), 500), "c": np.full((3, 5), 10)}
    assert balance_targets(wild) == {"b": 50}  # 20, 1000, 50 features: the big one down to the median, 50
    assert balance_targets({"a": np.ones((2, 3))}) == {}


def _lopsided(seed=0, precision=None):
    """The Experiment 2 recipe with one uninformative modality 500 times larger than the others (multinomial, or
    each object's histogram drawn from a Dirichlet-multinomial of ``precision`` around the flat mean)."""
    from mhdp.data import Dataset
    from mhdp.datasets import synthetic

    ds = synthetic(n_modalities=5, n_features=20, random_state=seed)
    rng = np.random.default_rng(seed)
    counts = dict(ds.counts)
    if precision is None:
        counts["big"] = rng.multinomial(10_000, np.full(10, 0.1), size=ds.n_objects)  # flat: no information at all
    else:
        theta = rng.dirichlet(np.full(10, precision / 10), size=ds.n_objects)
        counts["big"] = np.stack([rng.multinomial(10_000, t) for t in theta])
    return Dataset(ds.modalities + ("big",), counts, ds.object_ids, ds.labels, source="lopsided")


def test_balance_by_hand_recovers_what_a_huge_modality_hides(tmp_path):
    from sklearn.metrics import adjusted_rand_score

    from mhdp.model import MHDP
    from mhdp.representation import Representation

    ds = _lopsided()
    pure = ds.labels < 14
    raw = MHDP(n_iter=100, random_state=0, representation=Representation(balance=None)).fit(ds)
    # the median rule's total (the others' 20 features), set by hand: a flat multinomial modality is worth all its
    # features, so no worth rule scales it (test_dispersion_balance_...); a cap does
    assert balance_targets(ds.counts) == {"big": 20}
    auto = MHDP(n_iter=100, random_state=0, representation=Representation(balance={"big": 20})).fit(ds)
    ari_raw = adjusted_rand_score(ds.labels[pure], raw.training_argmax_[pure])
    ari_auto = adjusted_rand_score(ds.labels[pure], auto.training_argmax_[pure])
    assert auto.balance_ == {**{m: None for m in ds.modalities}, "big": 20} and raw.balance_ == {m: None for m in ds.modalities}
    assert ari_auto >= 0.9 and ari_raw <= ari_auto - 0.3, (ari_auto, ari_raw)
    assert set(auto.training_counts_["big"].sum(axis=1)) == {20}  # deterministic: every row to 20 exactly
    assert auto.n_features("m1") == 20 and auto.n_features("big") == 20  # the IG's N^m: median, capped by the total
    obs = auto.prepare_observation({"big": ds.counts["big"][0], "m1": ds.counts["m1"][0]})
    assert obs["big"].sum() == 20 and obs["m1"].sum() == 20
    loaded = MHDP.load(auto.save(tmp_path / "m.npz"))
    assert loaded.balance_ == auto.balance_ and loaded.features_ == auto.features_
    np.testing.assert_array_equal(loaded.prepare_observation({"big": ds.counts["big"][0]})["big"], obs["big"])


@pytest.mark.parametrize("n_iter, hyper", [(5, False), (100, False), (60, True)])
def test_comparable_modalities_are_left_alone(small_data, n_iter, hyper):
    from mhdp.model import MHDP
    from mhdp.representation import Representation

    # multinomial histograms of comparable sizes: the default's pilot ("worth-median") scales nothing, and the fit is
    # the balance=None fit bit for bit, whether it goes on from the pilot's sweeps (n_iter >= 20 pilot sweeps) or
    # starts afresh (n_iter = 5), with the concentrations resampled or not
    a = MHDP(n_iter=n_iter, resample_hyper=hyper, random_state=0).fit(small_data)
    b = MHDP(n_iter=n_iter, resample_hyper=hyper, random_state=0, representation=Representation(balance=None)).fit(small_data)
    np.testing.assert_array_equal(a.category_counts_, b.category_counts_)
    np.testing.assert_array_equal(a.log_joint_, b.log_joint_)
    assert a.lam_ == b.lam_ and a.gamma_ == b.gamma_
    assert all(v is None for v in a.balance_.values())


def test_dm_precision_recovers_a_planted_precision():
    from mhdp._balance import dm_precision

    rng = np.random.default_rng(1)
    assign = np.repeat(np.arange(4), 50)
    means = rng.dirichlet(np.ones(12), size=4)
    for c in (5.0, 50.0):
        x = np.stack([rng.multinomial(2000, rng.dirichlet(c * means[k])) for k in assign])
        est = dm_precision(x, assign)
        assert 0.7 * c <= est <= 1.4 * c, (c, est)
    x = np.stack([rng.multinomial(2000, means[k]) for k in assign])  # multinomial: no overdispersion
    est = dm_precision(x, assign)
    assert est > 20 * 2000, est  # worth N (1 + c) / (N + c) > 0.95 N


def test_dispersion_balance_scales_an_overdispersed_modality_to_its_worth_and_keeps_a_multinomial_one(tmp_path):
    from sklearn.metrics import adjusted_rand_score

    from mhdp.model import MHDP
    from mhdp.representation import Representation

    noisy = _lopsided(precision=20.0)
    pure = noisy.labels < 14
    m = MHDP(n_iter=100, random_state=0).fit(noisy)  # the default "adaptive" is "dispersion" here (sizes differ 500-fold)
    # worth of 10,000 features of precision 20: about 21, at least the median size 20
    assert 20 <= m.balance_["big"] <= 30 and all(m.balance_[k] is None for k in noisy.modalities if k != "big")
    assert adjusted_rand_score(noisy.labels[pure], m.training_argmax_[pure]) >= 0.9
    raw = MHDP(n_iter=100, random_state=0, representation=Representation(balance=None)).fit(noisy)
    assert adjusted_rand_score(noisy.labels[pure], raw.training_argmax_[pure]) < 0.5
    loaded = MHDP.load(m.save(tmp_path / "m.npz"))
    assert loaded.balance_ == m.balance_
    # multinomial histograms (no more spread than sampling noise) are worth all their features: left whole
    flat = MHDP(n_iter=30, random_state=0).fit(_lopsided())
    assert flat.balance_["big"] is None


def test_worth_balance_tempers_every_overdispersed_modality_and_only_those():
    from mhdp.data import Dataset
    from mhdp.datasets import synthetic
    from mhdp.model import MHDP

    ds = synthetic(n_modalities=4, n_features=200, random_state=2)
    rng = np.random.default_rng(2)
    counts = dict(ds.counts)
    # m2's histograms vary around the objects' classes like a Dirichlet-multinomial of precision 10
    lab = ds.labels
    cls_mean = {c: counts["m2"][lab == c].sum(axis=0) + 1.0 for c in np.unique(lab)}
    counts["m2"] = np.stack([rng.multinomial(200, rng.dirichlet(10 * cls_mean[c] / cls_mean[c].sum())) for c in lab])
    ds = Dataset(ds.modalities, counts, ds.object_ids, lab, source="overdispersed m2")
    from mhdp._balance import dispersion_targets

    # N (1 + c) / (N + c) at N = 200, c = 10: about 10 features of m2 are worth keeping (measured against the
    # classes here; a pilot fit splits overdispersed objects finer and measures a larger c)
    worth = dispersion_targets(ds.counts, lab, {}, every=True)
    assert set(worth) == {"m2"} and 5 <= worth["m2"] <= 200 // 3, worth
    # the default ("adaptive": sizes comparable, so "worth-median") floors m2 at the median worth, a whole
    # modality's here (the three multinomial ones are worth all their features): nothing is scaled
    assert MHDP(n_iter=5, random_state=0).fit(ds).balance_ == {m: None for m in ds.modalities}
    assert MHDP(n_iter=5, random_state=0, representation="dispersion").fit(ds).balance_ == {m: None for m in ds.modalities}


def _overdispersed(seed, precision, n_classes=4, per_class=10, n_modalities=4, n_bins=8, n_features=60):
    """Equal-sized modalities; each object's histogram is drawn from a Dirichlet-multinomial of ``precision`` around
    its class's mean (the objects of a class differ more than multinomial noise, as windows of a motion sensor do)."""
    from mhdp.data import Dataset

    rng = np.random.default_rng(seed)
    lab = np.repeat(np.arange(n_classes), per_class)
    counts = {}
    for m in range(n_modalities):
        theta = rng.dirichlet(np.ones(n_bins), size=n_classes)
        counts[f"m{m}"] = np.stack([rng.multinomial(n_features, rng.dirichlet(precision * theta[k])) for k in lab])
    return Dataset(tuple(counts), counts, [f"o{i}" for i in range(lab.size)], lab, source="overdispersed")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_adaptive_balance_recovers_classes_that_overdispersion_splits(seed, tmp_path):
    from sklearn.metrics import adjusted_rand_score

    from mhdp.errors import ModelFileError
    from mhdp.model import MHDP

    ds = _overdispersed(seed, precision=20.0)
    old = MHDP(n_iter=60, random_state=0, representation="dispersion").fit(ds)
    assert all(v is None for v in old.balance_.values())  # sizes comparable: "dispersion" does nothing
    assert adjusted_rand_score(ds.labels, old.training_argmax_) < 0.7  # and every class is split (13-15 categories)
    new = MHDP(n_iter=60, random_state=0).fit(ds)
    assert adjusted_rand_score(ds.labels, new.training_argmax_) >= 0.9
    # 60 features of precision 20 are worth 60 * 21 / 80 ~ 16; the pilot splits the classes and measures less spread
    # than there is (the upward bias of test_worth_balance_...): 26-33 here, and never the whole 60
    assert all(16 <= v <= 45 for v in new.balance_.values()), new.balance_
    assert new.get_params()["representation"] == "auto"
    path = new.save(tmp_path / "m.npz")
    loaded = MHDP.load(path)
    assert loaded.balance_ == new.balance_ and loaded.balance_rule_ == new.balance_rule_ == "worth-median"
    with np.load(path, allow_pickle=False) as f:  # a file naming "adaptive" as the rule applied is refused
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays.pop("meta")))
    meta["representation"]["rule"] = "adaptive"
    np.savez(tmp_path / "bad.npz", **arrays, meta=np.array(json.dumps(meta)))
    with pytest.raises(ModelFileError, match="rule"):
        MHDP.load(tmp_path / "bad.npz")
    x = {m: ds.counts[m][0] for m in ds.modalities}
    np.testing.assert_array_equal(loaded.recognize(x, random_state=1).posterior, new.recognize(x, random_state=1).posterior)


def test_worth_median_floors_each_modality_at_the_median_worth():
    from mhdp._balance import dispersion_targets, dm_precision

    ds = _overdispersed(0, precision=5.0, n_modalities=1, n_features=100)
    rng = np.random.default_rng(0)
    lab = ds.labels
    theta = rng.dirichlet(np.ones(8), size=4)
    counts = {"noisy": ds.counts["m0"]}  # precision 5
    for name, c in (("mid", 30.0), ("clean", 300.0)):
        counts[name] = np.stack([rng.multinomial(100, rng.dirichlet(c * theta[k])) for k in lab])
    worth = {}
    for m, x in counts.items():
        c = dm_precision(x, lab)
        worth[m] = 100 * (1 + c) / (100 + c)
    assert worth["noisy"] < worth["mid"] < worth["clean"] < 100
    floor = sorted(worth.values())[1]  # the median of three
    plain = dispersion_targets(counts, lab, {}, every=True)
    assert plain == {m: round(w) for m, w in worth.items()}
    floored = dispersion_targets(counts, lab, {}, every=True, median_floor=True)
    assert floored == {"noisy": round(floor), "mid": round(floor), "clean": round(worth["clean"])}
    # never scaled up: a modality smaller than the floor is left whole
    small = dict(counts, tiny=counts["noisy"][:, :8] // 20)
    out = dispersion_targets(small, lab, {}, every=True, median_floor=True)
    assert small["tiny"].sum(axis=1).mean() < min(out.values()) and "tiny" not in out


def test_adaptive_is_dispersion_when_the_sizes_differ_tenfold():
    from mhdp.model import MHDP

    ds = _lopsided(precision=20.0)
    a = MHDP(n_iter=30, random_state=0).fit(ds)
    b = MHDP(n_iter=30, random_state=0, representation="dispersion").fit(ds)
    assert a.balance_ == b.balance_ and a.balance_["big"] is not None
    assert a.balance_rule_ == b.balance_rule_ == "dispersion"
    np.testing.assert_array_equal(a.category_counts_, b.category_counts_)


@given(st.integers(0, 2**31 - 1), st.integers(2, 5), st.integers(1, 4), st.booleans())
@settings(max_examples=60, deadline=None)
def test_worth_rules_scale_down_only_and_respect_their_floors(seed, n_mod, n_cat, floor):
    from mhdp._balance import dispersion_targets, dm_precision

    rng = np.random.default_rng(seed)
    assign = rng.integers(0, n_cat, size=24)
    counts = {}
    for m in range(n_mod):
        size = int(rng.integers(1, 300))
        prec = float(rng.choice([0.5, 5.0, 50.0, 1e6, np.inf]))
        mean = rng.dirichlet(np.ones(6))  # prec inf: multinomial around one mean
        sizes = size + rng.integers(0, 4, size=assign.size)  # totals that vary by object
        counts[f"m{m}"] = np.stack([rng.multinomial(n, mean if np.isinf(prec) else rng.dirichlet(prec * mean + 1e-9))
                                    for n in sizes])
    out = dispersion_targets(counts, assign, {}, every=True, median_floor=floor)
    means = {m: float(c.sum(axis=1).mean()) for m, c in counts.items()}
    worth = {}
    for m, c in counts.items():
        p = dm_precision(c, assign)
        worth[m] = means[m] if not np.isfinite(p) else means[m] * (1 + p) / (means[m] + p)
    fl = float(np.median(list(worth.values())))
    for m, total in out.items():
        assert 1 <= total < means[m]  # only ever down, never to nothing
        assert total == max(1, round(max(worth[m], min(fl, means[m]) if floor else 1)))
    for m in counts:
        if m not in out:  # left whole: multinomial (worth = size), or worth (or the floor) at least its size, rounded
            assert worth[m] >= means[m] or round(max(worth[m], min(fl, means[m]) if floor else 1)) >= means[m]
        else:
            assert worth[m] < means[m]
    assert out == dispersion_targets(counts, assign, {}, every=True, median_floor=floor)  # deterministic


def test_cli_fit_says_what_the_balance_scaled(tmp_path, capsys):
    from conftest import write_generic

    from mhdp.cli import main
    from mhdp.model import MHDP

    ds = _overdispersed(0, precision=20.0)
    write_generic(tmp_path / "d", ds)
    assert main(["fit", str(tmp_path / "d"), "-o", str(tmp_path / "m.npz"), "--iterations", "40", "--seed", "0"]) == 0
    err = capsys.readouterr().err
    m = MHDP.load(tmp_path / "m.npz")
    assert m.balance_rule_ == "worth-median" and all(v is not None for v in m.balance_.values())
    assert "balance worth-median: histograms scaled down to at most " in err
    assert all(f"{t} ({k})" in err for k, t in m.balance_.items())
    assert main(["fit", str(tmp_path / "d"), "-o", str(tmp_path / "n.npz"), "--iterations", "40", "--representation",
                 "paper"]) == 0
    assert "scaled down" not in capsys.readouterr().err
