"""MHDP as a scikit-learn estimator: what fit takes, fit_predict / labels_, predict / predict_proba / score for new
objects, presets, the representation step and tempering after the fit, and the estimator checks that apply."""

import dataclasses
import warnings

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score
from sklearn.utils import estimator_checks

from conftest import write_generic
from mhdp.data import Dataset
from mhdp.errors import InputError
from mhdp.model import MHDP, NotFittedModelError
from mhdp.representation import PRESETS, Representation


def _plain(ds):
    """The counts alone: no labels, no settings, no actions."""
    return Dataset(ds.modalities, ds.counts, ds.object_ids)


def test_fit_takes_a_dataset_a_mapping_an_array_or_a_folder(small_data, tmp_path):
    ref = MHDP(n_iter=15, random_state=0).fit(_plain(small_data))
    from_map = MHDP(n_iter=15, random_state=0).fit({m: small_data.counts[m] for m in small_data.modalities})
    folder = write_generic(tmp_path / "d", small_data, labels=False)
    from_dir = MHDP(n_iter=15, random_state=0).fit(str(folder))
    for other in (from_map, from_dir):
        np.testing.assert_array_equal(other.category_counts_, ref.category_counts_)
        np.testing.assert_array_equal(other.log_joint_, ref.log_joint_)
    one = small_data.counts["m1"]
    a = MHDP(n_iter=10, random_state=0).fit(one)
    b = MHDP(n_iter=10, random_state=0).fit(Dataset(("x",), {"x": one}, None))
    assert a.modalities_ == ("x",)
    np.testing.assert_array_equal(a.category_counts_, b.category_counts_)
    for bad in (np.zeros(5), {"m1": np.ones(3)}, {}, 3.5, {"m1": np.ones((3, 2)), "m2": np.ones((4, 2))}):
        with pytest.raises(InputError):
            MHDP(n_iter=2).fit(bad)


def test_y_is_kept_as_the_labels_and_does_not_steer_the_fit(small_data):
    X = _plain(small_data)
    y = np.asarray(small_data.labels)
    with_y = MHDP(n_iter=15, random_state=2).fit(X, y)
    without = MHDP(n_iter=15, random_state=2).fit(X)
    np.testing.assert_array_equal(with_y.category_counts_, without.category_counts_)
    np.testing.assert_array_equal(with_y.training_labels_, y)
    assert without.training_labels_ is None
    for bad in (y[:-1], y.astype(float) + 0.5, np.stack([y, y])):
        with pytest.raises(InputError, match="y must"):
            MHDP(n_iter=2).fit(X, bad)


def test_fit_predict_is_fit_then_labels(small_data):
    labels = MHDP(n_iter=20, random_state=1).fit_predict(small_data)
    model = MHDP(n_iter=20, random_state=1).fit(small_data)
    np.testing.assert_array_equal(labels, model.labels_)
    np.testing.assert_array_equal(model.labels_, model.training_argmax_)


def test_predict_proba_is_recognition_with_missing_modalities(small_model, small_data):
    J = 6
    X = {m: small_data.counts[m][:J].copy() for m in ("m1", "m2")}
    X["m2"][::2] = 0  # objects 0, 2, 4 were seen through m1 only
    proba = small_model.predict_proba(X, n_samples=200, random_state=5)
    assert proba.shape == (J, small_model.n_categories_ + 1)
    np.testing.assert_allclose(proba.sum(axis=1), 1.0)
    obs = [{"m1": X["m1"][j]} if j % 2 == 0 else {"m1": X["m1"][j], "m2": X["m2"][j]} for j in range(J)]
    recs = small_model.recognize_batch(obs, 200, random_state=5)
    np.testing.assert_array_equal(proba, np.stack([r.posterior for r in recs]))
    np.testing.assert_array_equal(small_model.predict(X, n_samples=200, random_state=5), proba.argmax(axis=1))
    with pytest.raises(InputError, match="unknown modality"):
        small_model.predict_proba({"zz": X["m1"]})
    with pytest.raises(InputError, match="predict_proba"):  # a dataset is not a list of observations
        small_model.recognize_batch(small_data)
    with pytest.raises(InputError, match="bins"):
        small_model.predict_proba({"m1": X["m1"][:, :3]})


def test_predict_on_the_training_objects_recovers_the_planted_classes(synthetic_small):
    """Planted structure: the pure classes of the Experiment 2 recipe, fitted and then predicted from all modalities."""
    model = MHDP(n_iter=60, random_state=0).fit(synthetic_small)
    pure = synthetic_small.labels < 14
    pred = model.predict(synthetic_small, n_samples=200)
    assert adjusted_rand_score(synthetic_small.labels[pure], pred[pure]) >= 0.9
    assert adjusted_rand_score(model.labels_, pred) >= 0.9  # predict agrees with the fit's own assignment
    # score: ARI against labels when given, else the mean log predictive per feature
    assert model.score(synthetic_small, synthetic_small.labels, n_samples=200) == pytest.approx(
        adjusted_rand_score(synthetic_small.labels, pred))
    ll = model.score(_plain(synthetic_small), n_samples=200)
    rng = np.random.default_rng(0)
    shuffled = {m: rng.permuted(synthetic_small.counts[m], axis=1) for m in synthetic_small.modalities}
    assert np.isfinite(ll) and ll < 0
    assert model.score(shuffled, n_samples=200) < ll - 0.1  # the model prefers real histograms to scrambled ones


def test_unfitted_model_raises_not_fitted(small_data):
    from sklearn.exceptions import NotFittedError

    for call in (lambda m: m.predict(small_data), lambda m: m.labels_, lambda m: m.temper(0.5),
                 lambda m: m.save("x.npz"), lambda m: m.recognize({"m1": small_data.counts["m1"][0]})):
        with pytest.raises(NotFittedError):
            call(MHDP())
    with pytest.raises(InputError):  # and an InputError: the CLI's one-line message
        MHDP().predict(small_data)
    assert issubclass(NotFittedModelError, InputError)


def test_paper_preset_is_the_paper_model(small_data):
    paper = MHDP.paper(n_iter=12, random_state=3)
    assert paper.split_merge == 0 and paper.representation == PRESETS["paper"]
    assert paper.representation.to_json() == "paper"
    by_hand = MHDP(n_iter=12, random_state=3, split_merge=0,
                   representation=Representation(balance=None, variables=None)).fit(small_data)
    fitted = paper.fit(small_data)
    np.testing.assert_array_equal(fitted.category_counts_, by_hand.category_counts_)
    assert all(v is None for v in fitted.balance_.values()) and all(v is None for v in fitted.variables_.values())
    assert MHDP.paper(resample={"m1": 10}).representation.resample == {"m1": 10}
    assert MHDP.paper(split_merge=5).split_merge == 5


@pytest.mark.parametrize("bad, match", [
    (dict(balance="worth"), "balance must be"), (dict(balance="auto"), "balance must be"), (dict(balance=200), "balance"),
    (dict(variables="many"), "variables must be"), (dict(resample="paper"), "resample must be")])
def test_representation_refuses_dropped_and_bad_values(bad, match):
    with pytest.raises(InputError, match=match):
        Representation(**bad)


def test_representation_names_and_round_trip():
    for name, rep in PRESETS.items():
        assert rep.to_json() == name and Representation.from_json(name) == rep
    custom = Representation(balance={"v": 50}, variables=None, resample={"h": 30})
    assert Representation.from_json(custom.to_json()) == custom
    with pytest.raises(InputError, match="representation must be"):
        MHDP(representation="fancy").fit({"x": np.ones((3, 2), dtype=int)})
    with pytest.raises(InputError):
        Representation.from_json({"balance": None})


def test_temper_is_a_step_after_the_fit(small_model, small_data, tmp_path):
    model = MHDP.load(small_model.save(tmp_path / "m.npz"))
    before = model.category_counts_.copy()
    assert model.temper({"m2": 0.5}) is model
    assert model.temper_["m2"] == 0.5 and model.temper_["m1"] == 1.0
    np.testing.assert_array_equal(model.category_counts_, before)  # training untouched
    back = MHDP.load(model.save(tmp_path / "t.npz"))
    np.testing.assert_array_equal(back.emissions_["m2"], model.emissions_["m2"])
    model.temper(None)
    for m in model.modalities_:
        np.testing.assert_array_equal(model.emissions_[m], small_model.emissions_[m])
    with_labels = MHDP(n_iter=30, random_state=0).fit(small_data).temper("labels")
    assert all(0 < t <= 1 for t in with_labels.temper_.values())


def test_fit_params_are_run_time_choices(small_data):
    """Chains, threads and the progress bar go to fit(); with the same chains the result does not depend on the
    threads or the bar."""
    a = MHDP(n_iter=8, random_state=4).fit(small_data, n_chains=2, n_jobs=1)
    b = MHDP(n_iter=8, random_state=4).fit(small_data, n_chains=2, n_jobs=2, progress=True)
    np.testing.assert_array_equal(a.category_counts_, b.category_counts_)
    assert a.n_chains_ == 2 and "n_chains" not in MHDP().get_params()


#: The estimator checks that apply to a model of count data. The others feed continuous or negative values
#: (MHDP takes counts, and refuses anything else with a DataError), sparse matrices or sample_weight.
APPLICABLE_CHECKS = (
    "check_parameters_default_constructible", "check_no_attributes_set_in_init", "check_get_params_invariance",
    "check_set_params", "check_estimator_cloneable", "check_estimator_repr", "check_estimators_unfitted",
    "check_do_not_raise_errors_in_init_or_set_params", "check_mixin_order", "check_valid_tag_types",
    "check_fit_non_negative", "check_fit1d",
)


@pytest.mark.parametrize("check", APPLICABLE_CHECKS)
def test_sklearn_estimator_checks_that_apply(check):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        getattr(estimator_checks, check)("MHDP", MHDP(n_iter=3, random_state=0))


def test_clone_of_a_representation_is_equal():
    import sklearn.base

    m = MHDP(representation=Representation(balance={"v": 3}, variables=None))
    c = sklearn.base.clone(m)
    assert c.representation == m.representation and dataclasses.is_dataclass(c.representation)
