"""Tests of mhdp.bof: k-means bag-of-features encoding."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from sklearn.base import clone

from mhdp.bof import PAPER_WORDS, BagOfFeatures, Codebook
from mhdp.errors import DataError, InputError, ModelFileError

# --------------------------------------------------------------------------- planted data


def planted(n_clusters, dim, mixtures, *, seed, spread=0.05, sep=10.0, dtype=np.float64):
    """Objects whose feature vectors are drawn from well-separated Gaussian clusters.

    ``mixtures[j][k]`` is the exact number of vectors of object ``j`` drawn from cluster ``k``.
    Returns the per-object arrays and the true centers.
    """
    rng = np.random.default_rng(seed)
    # Centers on scaled corners/axes so that every pair is at least ``sep`` apart.
    centers = np.zeros((n_clusters, dim))
    for k in range(n_clusters):
        centers[k, k % dim] = sep * (1 + k // dim)
    objects = []
    for counts in mixtures:
        labels = np.repeat(np.arange(n_clusters), counts)
        rng.shuffle(labels)
        x = centers[labels] + spread * rng.standard_normal((labels.size, dim))
        objects.append(x.astype(dtype))
    return objects, centers


def match_words(hist, truth):
    """Column permutation ``perm`` with ``hist[:, perm] == truth`` (or None)."""
    k = truth.shape[1]
    for perm in itertools.permutations(range(k)):
        if np.array_equal(hist[:, list(perm)], truth):
            return list(perm)
    return None


MIX = np.array(
    [
        [30, 0, 0, 10],
        [0, 25, 5, 0],
        [10, 10, 10, 10],
        [0, 0, 40, 1],
        [7, 0, 0, 0],
    ]
)


# --------------------------------------------------------------------------- Codebook


def test_planted_mixtures_recovered_exactly():
    objects, _ = planted(4, 3, MIX, seed=1)
    hist = Codebook(4, random_state=0).fit_transform(objects)
    assert hist.dtype == np.int64
    assert hist.shape == MIX.shape
    assert match_words(hist, MIX) is not None


def test_centers_close_to_planted_centers():
    objects, centers = planted(4, 3, MIX, seed=2)
    book = Codebook(4, random_state=3).fit(objects)
    assert book.cluster_centers_.shape == (4, 3)
    assert book.n_features_in_ == 3
    assert book.algorithm_ == "kmeans"
    d = np.linalg.norm(book.cluster_centers_[:, None, :] - centers[None], axis=2)
    assert np.all(d.min(axis=1) < 0.1)
    assert sorted(d.argmin(axis=1)) == [0, 1, 2, 3]


def test_transform_new_objects_with_known_mixtures():
    objects, _ = planted(4, 3, MIX, seed=4)
    book = Codebook(4, random_state=0).fit(objects)
    perm = match_words(book.transform(objects), MIX)
    new_mix = np.array([[1, 2, 3, 4], [0, 0, 0, 9]])
    new, _ = planted(4, 3, new_mix, seed=99)
    assert np.array_equal(book.transform(new)[:, perm], new_mix)


def test_row_sums_equal_number_of_vectors():
    rng = np.random.default_rng(5)
    objects = [rng.normal(size=(n, 6)) for n in (1, 17, 40, 3, 250)]
    book = Codebook(7, random_state=0)
    hist = book.fit_transform(objects)
    assert hist.shape == (5, 7)
    assert hist.sum(axis=1).tolist() == [1, 17, 40, 3, 250]
    assert (hist >= 0).all()


def test_fit_transform_equals_fit_then_transform():
    rng = np.random.default_rng(6)
    objects = [rng.normal(size=(30, 4)) for _ in range(6)]
    a = Codebook(5, random_state=11).fit_transform(objects)
    b = Codebook(5, random_state=11).fit(objects).transform(objects)
    assert np.array_equal(a, b)


def test_predict_matches_histograms():
    rng = np.random.default_rng(7)
    objects = [rng.normal(size=(20, 2)) for _ in range(3)]
    book = Codebook(4, random_state=0).fit(objects)
    for obj, row in zip(objects, book.transform(objects)):
        assert np.array_equal(np.bincount(book.predict(obj), minlength=4), row)


def test_same_seed_identical_codebook_and_different_seed_allowed():
    rng = np.random.default_rng(8)
    objects = [rng.normal(size=(50, 5)) for _ in range(4)]
    a = Codebook(6, random_state=123).fit(objects)
    b = Codebook(6, random_state=123).fit(objects)
    assert np.array_equal(a.cluster_centers_, b.cluster_centers_)
    assert np.array_equal(a.transform(objects), b.transform(objects))
    # Generators seeded alike give the same codebook too.
    c = Codebook(6, random_state=np.random.default_rng(5)).fit(objects)
    d = Codebook(6, random_state=np.random.default_rng(5)).fit(objects)
    assert np.array_equal(c.cluster_centers_, d.cluster_centers_)


def test_constructor_only_stores_params_and_clone_works():
    book = Codebook(3, random_state=1, n_init=2, max_iter=10)
    assert book.get_params()["n_words"] == 3
    assert not hasattr(book, "cluster_centers_")
    fitted = book.fit([np.arange(12.0).reshape(6, 2)])
    twin = clone(fitted)
    assert twin.get_params() == book.get_params()
    assert not hasattr(twin, "cluster_centers_")


def test_float32_input_and_lists_accepted():
    objects, _ = planted(4, 3, MIX, seed=9, dtype=np.float32)
    hist32 = Codebook(4, random_state=0).fit_transform(objects)
    assert match_words(hist32, MIX) is not None
    as_lists = [o.tolist() for o in objects]
    assert match_words(Codebook(4, random_state=0).fit_transform(as_lists), MIX) is not None


def test_minibatch_used_above_threshold():
    objects, _ = planted(4, 3, MIX, seed=10)
    book = Codebook(4, random_state=0, minibatch_above=50, batch_size=64)
    hist = book.fit_transform(objects)
    assert book.algorithm_ == "minibatch"
    assert match_words(hist, MIX) is not None
    again = Codebook(4, random_state=0, minibatch_above=50, batch_size=64).fit(objects)
    assert np.array_equal(again.cluster_centers_, book.cluster_centers_)


def test_exactly_n_words_vectors_is_enough():
    x = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    hist = Codebook(3, random_state=0).fit_transform([x[:1], x[1:]])
    assert sorted(hist.sum(axis=0).tolist()) == [1, 1, 1]
    assert hist.sum(axis=1).tolist() == [1, 2]


def test_empty_object_allowed_gives_zero_row():
    objects, _ = planted(4, 3, MIX, seed=11)
    with_empty = objects[:2] + [np.empty((0, 3))] + objects[2:] + [np.empty((0,))]
    book = Codebook(4, random_state=0, allow_empty=True)
    hist = book.fit_transform(with_empty)
    assert hist.shape == (7, 4)
    assert hist[2].tolist() == [0, 0, 0, 0] and hist[6].tolist() == [0, 0, 0, 0]
    perm = match_words(np.delete(hist, [2, 6], axis=0), MIX)
    assert perm is not None
    assert np.array_equal(book.transform([[]]), np.zeros((1, 4), dtype=np.int64))
    assert book.transform([]).shape == (0, 4)


# --------------------------------------------------------------------------- Codebook errors


def good_objects():
    rng = np.random.default_rng(12)
    return [rng.normal(size=(10, 3)) for _ in range(4)]


@pytest.mark.parametrize("shape", [(0, 3), (0,)])
def test_empty_object_rejected_by_default(shape):
    objects = good_objects()
    objects[2] = np.empty(shape)
    with pytest.raises(DataError, match=r"object 2 has no feature vectors.*allow_empty"):
        Codebook(3, random_state=0).fit(objects)
    book = Codebook(3, random_state=0).fit(good_objects())
    with pytest.raises(DataError, match=r"object 2 has no feature vectors"):
        book.transform(objects)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_names_object_and_row(bad):
    objects = good_objects()
    objects[1] = objects[1].copy()
    objects[1][7, 2] = bad
    with pytest.raises(DataError, match=r"object 1, feature vector 7 \(column 2\) is not finite"):
        Codebook(3, random_state=0).fit(objects)
    book = Codebook(3, random_state=0).fit(good_objects())
    with pytest.raises(DataError, match=r"object 1, feature vector 7"):
        book.transform(objects)


def test_not_two_dimensional_names_object():
    objects = good_objects()
    objects[3] = np.zeros(5)
    with pytest.raises(DataError, match=r"object 3: expected a 2-D .* got shape \(5,\)"):
        Codebook(3).fit(objects)
    objects[3] = np.zeros((2, 2, 3))
    with pytest.raises(DataError, match=r"object 3: expected a 2-D"):
        Codebook(3).fit(objects)


def test_inconsistent_dimension_names_object():
    objects = good_objects()
    objects[2] = np.zeros((4, 5))
    with pytest.raises(DataError, match=r"object 2: feature vectors have dimension 5, expected 3"):
        Codebook(3).fit(objects)
    book = Codebook(3, random_state=0).fit(good_objects())
    with pytest.raises(DataError, match=r"object 0: feature vectors have dimension 2, expected 3"):
        book.transform([np.zeros((4, 2))])
    with pytest.raises(DataError, match=r"object 1: feature vectors have dimension 4, expected 3"):
        Codebook(3, allow_empty=True).fit([np.zeros((4, 3)), np.zeros((0, 4))])


def test_non_numeric_names_object():
    objects = good_objects()
    objects[1] = np.array([["a", "b", "c"]])
    with pytest.raises(DataError, match=r"object 1: feature vectors must be real numbers"):
        Codebook(3).fit(objects)
    objects[1] = np.ones((2, 3), dtype=complex)
    with pytest.raises(DataError, match=r"object 1: feature vectors must be real numbers"):
        Codebook(3).fit(objects)


def test_too_few_vectors_clear_error():
    objects = [np.zeros((2, 3)), np.ones((1, 3))]
    with pytest.raises(DataError, match=r"only 3 feature vectors pooled over 2 objects, fewer than n_words=4"):
        Codebook(4).fit(objects)


def test_too_few_distinct_vectors_clear_error():
    objects = [np.zeros((10, 3)), np.ones((10, 3))]
    with pytest.raises(DataError, match=r"fewer than n_words=3 distinct"):
        Codebook(3, random_state=0).fit(objects)


def test_not_a_list_of_objects():
    with pytest.raises(DataError, match=r"one \(n_i, dim\) array .* per object.*single array"):
        Codebook(2).fit(np.zeros((10, 3)))
    with pytest.raises(DataError, match=r"no objects"):
        Codebook(2).fit([])
    with pytest.raises(DataError, match=r"per object"):
        Codebook(2).fit("abc")


def test_modality_named_in_codebook_errors():
    with pytest.raises(DataError, match=r"modality 'h'.*object 0 has no feature vectors"):
        Codebook(2, modality="h").fit([np.empty((0, 3))])


@pytest.mark.parametrize("n_words", [0, -1, 2.5, True, None])
def test_bad_n_words(n_words):
    with pytest.raises(InputError, match="n_words"):
        Codebook(n_words).fit(good_objects())


def test_transform_before_fit():
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError):
        Codebook(2).transform(good_objects())


# --------------------------------------------------------------------------- BagOfFeatures


def multimodal(seed=0):
    v_mix = MIX
    h_mix = np.array([[10, 0], [0, 10], [5, 5], [3, 7], [9, 1]])
    v, _ = planted(4, 8, v_mix, seed=seed)
    h, _ = planted(2, 3, h_mix, seed=seed + 1)
    return {"v": v, "h": h}, {"v": v_mix, "h": h_mix}


def test_paper_words():
    assert PAPER_WORDS == {"v": 25, "as": 25, "ah": 25, "h": 5}


def test_bag_of_features_recovers_each_modality():
    feats, truth = multimodal()
    bof = BagOfFeatures({"v": 4, "h": 2}, random_state=0)
    out = bof.fit_transform(feats)
    assert list(out) == ["v", "h"]
    assert bof.modalities_ == ["v", "h"]
    for m in feats:
        assert out[m].dtype == np.int64
        assert match_words(out[m], truth[m]) is not None
        assert np.array_equal(out[m].sum(axis=1), [len(o) for o in feats[m]])
    again = bof.transform(feats)
    assert all(np.array_equal(again[m], out[m]) for m in feats)


def test_bag_of_features_same_seed_identical_any_dict_order():
    feats, _ = multimodal(3)
    a = BagOfFeatures({"v": 4, "h": 2}, random_state=42).fit(feats)
    b = BagOfFeatures({"h": 2, "v": 4}, random_state=42).fit({"h": feats["h"], "v": feats["v"]})
    for m in feats:
        assert np.array_equal(a.codebooks_[m].cluster_centers_, b.codebooks_[m].cluster_centers_)


def test_transform_subset_of_modalities():
    feats, _ = multimodal()
    bof = BagOfFeatures({"v": 4, "h": 2}, random_state=0).fit(feats)
    out = bof.transform({"h": feats["h"][:2]})
    assert list(out) == ["h"] and out["h"].shape == (2, 2)


def test_state_dict_round_trip_npz(tmp_path):
    feats, _ = multimodal(5)
    bof = BagOfFeatures({"v": 4, "h": 2}, random_state=1, allow_empty=True).fit(feats)
    state = bof.state_dict()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in state.values())
    path = tmp_path / "model.npz"
    np.savez(path, other=np.arange(3), **state)
    with np.load(path, allow_pickle=False) as npz:
        loaded = BagOfFeatures.from_state_dict(npz)
    rng = np.random.default_rng(0)
    new = {"v": [rng.normal(scale=10, size=(30, 8)), np.empty((0, 8))], "h": [rng.normal(size=(9, 3)), np.zeros((1, 3))]}
    for data in (feats, new):
        a, b = bof.transform(data), loaded.transform(data)
        assert list(a) == list(b)
        assert all(np.array_equal(a[m], b[m]) for m in a)
    assert loaded.modalities_ == ["v", "h"]
    for m in feats:
        assert np.array_equal(loaded.codebooks_[m].cluster_centers_, bof.codebooks_[m].cluster_centers_)
    assert BagOfFeatures.from_state_dict(bof.state_dict()).modalities_ == ["v", "h"]


def test_from_state_dict_bad_state():
    feats, _ = multimodal()
    state = BagOfFeatures({"v": 4, "h": 2}, random_state=0).fit(feats).state_dict()
    missing = dict(state)
    del missing["bof_centers_1"]
    with pytest.raises(ModelFileError, match="bof_centers_1"):
        BagOfFeatures.from_state_dict(missing)
    with pytest.raises(ModelFileError, match="version"):
        BagOfFeatures.from_state_dict({**state, "bof_version": np.array(99)})
    bad = dict(state)
    bad["bof_centers_0"] = np.full((4, 8), np.nan)
    with pytest.raises(ModelFileError, match="'v'.*NaN"):
        BagOfFeatures.from_state_dict(bad)


def test_unknown_modality_named():
    feats, _ = multimodal()
    bof = BagOfFeatures({"v": 4, "h": 2}, random_state=0).fit(feats)
    with pytest.raises(DataError, match=r"modality 'as': unknown modality"):
        bof.transform({"as": feats["h"]})
    with pytest.raises(DataError, match=r"modality 'x': unknown modality"):
        BagOfFeatures({"v": 4, "h": 2}).fit({**feats, "x": feats["h"]})


def test_missing_modality_in_fit_named():
    feats, _ = multimodal()
    with pytest.raises(DataError, match=r"modality 'h': no feature vectors"):
        BagOfFeatures({"v": 4, "h": 2}).fit({"v": feats["v"]})


def test_object_counts_must_agree_across_modalities():
    feats, _ = multimodal()
    with pytest.raises(DataError, match=r"modality 'h': 4 objects given, but 5 for modality 'v'"):
        BagOfFeatures({"v": 4, "h": 2}).fit({"v": feats["v"], "h": feats["h"][:4]})


def test_bag_of_features_errors_name_modality_and_object():
    feats, _ = multimodal()
    feats["h"][3] = feats["h"][3].copy()
    feats["h"][3][0, 1] = np.nan
    with pytest.raises(DataError, match=r"modality 'h': object 3, feature vector 0 \(column 1\) is not finite"):
        BagOfFeatures({"v": 4, "h": 2}).fit(feats)
    feats, _ = multimodal()
    bof = BagOfFeatures({"v": 4, "h": 2}, random_state=0).fit(feats)
    with pytest.raises(DataError, match=r"modality 'v': object 1 has no feature vectors"):
        bof.transform({"v": [feats["v"][0], np.empty((0, 8))]})
    with pytest.raises(DataError, match=r"modality 'v': only 5 feature vectors"):
        BagOfFeatures({"v": 6, "h": 2}).fit({"v": [np.eye(8)[:5]], "h": [feats["h"][0]]})


def test_bad_feature_container():
    with pytest.raises(DataError, match="dict of modality"):
        BagOfFeatures({"v": 2}).fit([np.zeros((3, 2))])
    with pytest.raises(InputError, match="n_words"):
        BagOfFeatures({"v": 0}).fit({"v": [np.zeros((3, 2))]})
    with pytest.raises(InputError, match="n_words"):
        BagOfFeatures({}).fit({"v": [np.zeros((3, 2))]})
