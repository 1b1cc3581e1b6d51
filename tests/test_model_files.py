"""Model files are input from someone else: every crafted or damaged file is refused with a ModelFileError
(one line, saying what is wrong), before anything reaches a compiled kernel; and resource limits."""

import io
import json
import math
import zipfile

import numpy as np
import pytest

from mhdp.data import Dataset
from mhdp.errors import InputError, ModelFileError
from mhdp._modelfile import MAX_MEMBER_BYTES
from conftest import patch_declared_size, read_model_file, write_model_file
from mhdp.model import MHDP


@pytest.fixture(scope="module")
def small_model(synthetic_small):
    return MHDP(n_iter=5, random_state=0).fit(synthetic_small)


@pytest.fixture(scope="module")
def model_file(small_model, tmp_path_factory):
    return small_model.save(tmp_path_factory.mktemp("model") / "model.npz")


_read, _write = read_model_file, write_model_file


def _assert_refused(path, *words):
    with pytest.raises(ModelFileError) as exc:
        MHDP.load(path)
    msg = str(exc.value)
    assert "\n" not in msg and "allow_pickle" not in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


# ---------------------------------------------------------------- not a model file at all
def _zip_with(members):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, payload in members.items():
            zf.writestr(name, payload)
    return buf.getvalue()


def _npy(arr, allow_pickle=False):
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


CORRUPT = {
    "junk": lambda good: b"not a zip file at all",
    "empty": lambda good: b"",
    "truncated": lambda good: good[: len(good) // 2],
    "flipped_bytes": lambda good: good[:200] + bytes(b ^ 0xFF for b in good[200:400]) + good[400:],
    "zip_of_text": lambda good: _zip_with({"readme.txt": b"hello"}),
    "npz_without_meta": lambda good: _zip_with({"a.npy": _npy(np.zeros(3))}),
    "pickled_meta": lambda good: _zip_with({"meta.npy": _npy(np.array([{"format": "mhdp-model"}], dtype=object),
                                                             allow_pickle=True)}),
    "meta_not_a_string": lambda good: _zip_with({"meta.npy": _npy(np.arange(3))}),
    "meta_not_json": lambda good: _zip_with({"meta.npy": _npy(np.array("{not json"))}),
    "other_format": lambda good: _zip_with({"meta.npy": _npy(np.array(json.dumps({"format": "other"})))}),
    "bad_npy_header": lambda good: _zip_with({"meta.npy": b"\x93NUMPY\x01\x00garbage"}),
}


@pytest.mark.parametrize("case", sorted(CORRUPT))
def test_corrupt_files_are_not_model_files(case, model_file, tmp_path):
    p = tmp_path / "bad.npz"
    p.write_bytes(CORRUPT[case](model_file.read_bytes()))
    _assert_refused(p, "not an mhdp model file")


def test_missing_file_and_directory(tmp_path):
    _assert_refused(tmp_path / "missing.npz", "no such model file")
    _assert_refused(tmp_path, "no such model file")


# ---------------------------------------------------------------- members: only the known ones, sizes capped
_patch_declared_size = patch_declared_size


def _add_member(blob, name, payload, compress=True):
    buf = io.BytesIO(blob)
    with zipfile.ZipFile(buf, "a", compression=zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        zf.writestr(name, payload)
    return buf.getvalue()


MEMBERS = {
    "unknown_small_member": lambda good: _add_member(good, "extra.npy", _npy(np.zeros(3))),
    "unknown_non_npy_member": lambda good: _add_member(good, "notes.txt", b"hi"),
    "zip_bomb_member": lambda good: _add_member(good, "bomb.npy", b"\0" * (64 * 2**20)),
    "known_member_declaring_4GiB": lambda good: _patch_declared_size(good, "category_counts.npy", 2**32 - 16),
    "known_member_declaring_more_than_its_header": lambda good: _patch_declared_size(
        good, "log_joint.npy", len(_npy(np.zeros(5))) + 8),
    "duplicate_member": lambda good: _add_member(good, "lam_trace.npy", _npy(np.ones(5))),
    "training_counts_of_unknown_modality": lambda good: _add_member(good, "training_counts/zz.npy",
                                                                   _npy(np.zeros((63, 10), dtype=np.int64))),
}


@pytest.mark.parametrize("case", sorted(MEMBERS))
def test_unknown_or_oversized_members_are_refused(case, model_file, tmp_path):
    p = tmp_path / "bad.npz"
    with pytest.warns(UserWarning) if case == "duplicate_member" else _nothing():
        blob = MEMBERS[case](model_file.read_bytes())
    p.write_bytes(blob)
    _assert_refused(p)


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_member_cap_is_documented():
    assert MAX_MEMBER_BYTES <= 2**30


# ---------------------------------------------------------------- malformed metadata
def _set(key, value):
    def f(meta):
        meta[key] = value
        return meta
    return f


def _del(key):
    def f(meta):
        del meta[key]
        return meta
    return f


def _param(key, value):
    def f(meta):
        meta["params"][key] = value
        return meta
    return f


def _sub(key, mod, value):
    def f(meta):
        meta[key][mod] = value
        return meta
    return f


META = {
    "a_list": lambda meta: [meta],
    "a_number": lambda meta: 3,
    "a_string": lambda meta: "mhdp-model",
    "null": lambda meta: None,
    "format_version_true": _set("format_version", True),
    "format_version_99": _set("format_version", 99),
    "format_version_string": _set("format_version", "2"),
    "format_version_missing": _del("format_version"),
    "params_missing": _del("params"),
    "params_a_list": _set("params", [1, 2]),
    "params_unknown_key": _param("nonsense", 1),
    "params_n_iter_string": _param("n_iter", "200"),
    "params_hyper_prior_number": _param("hyper_prior", 1.0),
    "params_weights_list": _param("weights", [1.0]),
    "params_resample_hyper_string": _param("resample_hyper", "yes"),
    "unknown_key": _set("extra", 1),
    "modalities_missing": _del("modalities"),
    "modalities_a_string": _set("modalities", "m1"),
    "modalities_empty": _set("modalities", []),
    "modalities_repeated": lambda meta: {**meta, "modalities": ["m1"] * len(meta["modalities"])},
    "dims_a_list": _set("dims", [10] * 20),
    "dims_zero": _sub("dims", "m1", 0),
    "dims_float": _sub("dims", "m1", 10.5),
    "weight_negative": _sub("weights", "m1", -1.0),
    "weight_huge": _sub("weights", "m1", 1e300),
    "weight_string": _sub("weights", "m1", "1"),
    "alpha0_missing_modality": lambda meta: {**meta, "alpha0": {"m1": 1.0}},
    "alpha0_zero": _sub("alpha0", "m2", 0.0),
    "resample_zero": lambda meta: {**meta, "representation": {**meta["representation"],
                                                              "resample": {**meta["representation"]["resample"], "m1": 0}}},
    "balance_negative": lambda meta: {**meta, "representation": {**meta["representation"],
                                                                 "balance": {**meta["representation"]["balance"], "m1": -3}}},
    "variables_not_dividing": lambda meta: {**meta, "representation": {**meta["representation"],
                                                                       "variables": {**meta["representation"]["variables"], "m1": 3}}},
    "rule_unknown": lambda meta: {**meta, "representation": {**meta["representation"], "rule": "auto"}},
    "representation_extra_key": lambda meta: {**meta, "representation": {**meta["representation"], "temper": 1}},
    "representation_missing": _del("representation"),
    "temper_missing": _del("temper"),
    "temper_zero": _sub("temper", "m1", 0.0),
    "chains_missing": _del("chains"),
    "object_ids_repeated": lambda meta: {**meta, "object_ids": [meta["object_ids"][0]] * len(meta["object_ids"])},
    "param_representation_unknown": _param("representation", "fancy"),
    "param_representation_bad_balance": _param("representation", {"balance": "worth", "variables": "auto",
                                                                    "resample": None}),
    "lam_zero": _set("lam", 0.0),
    "lam_huge": _set("lam", 1e7),
    "gamma_string": _set("gamma", "1"),
    "gamma_null": _set("gamma", None),
    "n_tables_wrong": lambda meta: {**meta, "n_tables": meta["n_tables"] + 1},
    "n_tables_negative": _set("n_tables", -1),
    "object_ids_a_string": _set("object_ids", "object01"),
    "object_ids_too_few": lambda meta: {**meta, "object_ids": meta["object_ids"][:-1]},
    "object_ids_numbers": lambda meta: {**meta, "object_ids": list(range(len(meta["object_ids"])))},
    "actions_unknown_modality": _set("actions", {"look": ["zz"]}),
    "actions_a_list": _set("actions", ["m1"]),
    "actions_empty_action": _set("actions", {"look": []}),
    "seed_negative": _set("seed", -1),
    "seed_float": _set("seed", 1.5),
}


@pytest.mark.parametrize("case", sorted(META))
def test_malformed_metadata(case, model_file, tmp_path):
    meta, data = _read(model_file)
    _assert_refused(_write(tmp_path / "bad.npz", None, data, raw_meta=json.dumps(META[case](meta))))


@pytest.mark.parametrize("raw", ['{"format": "mhdp-model", "format_version": 2, "lam": NaN}', '{"lam": Infinity}'])
def test_json_nan_is_refused(raw, model_file, tmp_path):
    _, data = _read(model_file)
    _assert_refused(_write(tmp_path / "bad.npz", None, data, raw_meta=raw))


# ---------------------------------------------------------------- arrays against the metadata and each other
def _arr(key, fn):
    def f(data, meta):
        data[key] = fn(data[key])
        return data
    return f


def _drop(key):
    def f(data, meta):
        del data[key]
        return data
    return f


def _fewer_tables(data, meta):
    """category_tables shorter than the categories, with a matching table count in the metadata."""
    data["category_tables"] = data["category_tables"][:-1]
    meta["n_tables"] = int(data["category_tables"].sum())
    return data


def _nan_at(a):
    a = a.astype(np.float64).copy()
    a.flat[0] = np.nan
    return a


def _unnormalise(a):
    a = a.copy()
    a[0] *= 0.5
    return a


ARRAYS = {
    "tables_shorter_than_categories": _fewer_tables,
    "tables_not_summing_to_n_tables": _arr("category_tables", lambda a: a + 1),
    "tables_longer_than_categories": _arr("category_tables", lambda a: np.concatenate([a, [1]])),
    "tables_zero": _arr("category_tables", lambda a: np.where(np.arange(a.size) == 0, 0, a)),
    "tables_negative": _arr("category_tables", lambda a: -a),
    "tables_float": _arr("category_tables", lambda a: a.astype(np.float64)),
    "tables_2d": _arr("category_tables", lambda a: a[None, :]),
    "no_categories": lambda d, meta: {**d, "category_tables": d["category_tables"][:0],
                                "category_counts": d["category_counts"][:0],
                                "category_posterior": d["category_posterior"][:, :0]},
    "counts_too_few_bins": _arr("category_counts", lambda a: a[:, :-1]),
    "counts_1d": _arr("category_counts", lambda a: a.ravel()),
    "counts_nan": _arr("category_counts", _nan_at),
    "counts_inf": _arr("category_counts", lambda a: np.where(a == a.max(), np.inf, a)),
    "counts_negative": _arr("category_counts", lambda a: a - 5.0),
    "counts_complex": _arr("category_counts", lambda a: a.astype(np.complex128)),
    "counts_strings": _arr("category_counts", lambda a: a.astype(str)),
    "counts_bool": _arr("category_counts", lambda a: a > 0),
    "posterior_rows_not_summing_to_1": _arr("category_posterior", _unnormalise),
    "posterior_negative": _arr("category_posterior", lambda a: a - 0.1 + 0.1 * a.shape[1] * (np.arange(a.shape[1]) == 0)),
    "posterior_wrong_objects": _arr("category_posterior", lambda a: a[:-1]),
    "posterior_nan": _arr("category_posterior", _nan_at),
    "log_joint_empty": _arr("log_joint", lambda a: a[:0]),
    "log_joint_2d": _arr("log_joint", lambda a: a[None, :]),
    "log_joint_missing": _drop("log_joint"),
    "lam_trace_wrong_length": _arr("lam_trace", lambda a: a[:-1]),
    "gamma_trace_negative": _arr("gamma_trace", lambda a: -a),
    "training_counts_wrong_bins": _arr("training_counts/m1", lambda a: a[:, :-1]),
    "training_counts_wrong_objects": _arr("training_counts/m3", lambda a: a[:-1]),
    "training_counts_negative": _arr("training_counts/m2", lambda a: a - 100),
    "training_counts_float": _arr("training_counts/m2", lambda a: a + 0.5),
    "training_counts_missing": _drop("training_counts/m20"),
}


@pytest.mark.parametrize("case", sorted(ARRAYS))
def test_inconsistent_arrays(case, model_file, tmp_path):
    meta, data = _read(model_file)
    data = ARRAYS[case](data, meta)
    _assert_refused(_write(tmp_path / "bad.npz", meta, data), "invalid mhdp model file")


def test_a_valid_file_still_loads_and_agrees(small_model, model_file, tmp_path):
    m = MHDP.load(model_file)
    np.testing.assert_array_equal(m.category_counts_, small_model.category_counts_)
    assert m.seed_ == small_model.seed_ == 0
    # rewritten by hand with the same content (uncompressed, Fortran order): still fine
    meta, data = _read(model_file)
    data["category_counts"] = np.asfortranarray(data["category_counts"])
    m2 = MHDP.load(_write(tmp_path / "same.npz", meta, data))
    np.testing.assert_array_equal(m2.category_counts_, small_model.category_counts_)


# ---------------------------------------------------------------- numbers: bounded, and no NaN model is saved
def _broken(model, **attrs):
    import copy

    m = copy.deepcopy(model)
    for k, v in attrs.items():
        setattr(m, k, v)
    return m


SAVE = {
    "nan_counts": lambda m: _broken(m, category_counts_=_nan_at(m.category_counts_)),
    "nan_posterior": lambda m: _broken(m, category_posterior_=_nan_at(m.category_posterior_)),
    "nan_log_joint": lambda m: _broken(m, log_joint_=_nan_at(m.log_joint_)),
    "inf_lam": lambda m: _broken(m, lam_=math.inf),
    "nan_gamma": lambda m: _broken(m, gamma_=math.nan),
    "huge_weight": lambda m: _broken(m, weights_={**m.weights_, "m1": 1e300}),
}


@pytest.mark.parametrize("case", sorted(SAVE))
def test_refuses_to_save_a_broken_model(case, small_model, tmp_path):
    with pytest.raises(InputError, match="cannot save"):
        SAVE[case](small_model).save(tmp_path / "m.npz")
    assert not (tmp_path / "m.npz").exists()


@pytest.mark.parametrize("kw", [dict(lam=1e308), dict(gamma=2e6), dict(alpha0=1e300), dict(weights={"m1": 1e308}),
                                dict(alpha0={"m1": math.nan}), dict(weights=-1.0)])
def test_parameters_are_bounded(kw, synthetic_small):
    with pytest.raises(InputError, match="positive number|at most 1e"):
        MHDP(n_iter=1, **kw).fit(synthetic_small)


# ---------------------------------------------------------------- resources
@pytest.mark.parametrize("kw", [dict(n_samples=10**9), dict(n_samples=10**7, n_chains=1)])
def test_too_many_samples_refused_before_running(kw, small_model, synthetic_small, monkeypatch):
    from mhdp import _resources

    monkeypatch.setattr(_resources, "memory_budget", lambda: 2**30)  # the same refusal on any machine
    with pytest.raises(InputError, match="lower n_samples"):
        small_model.recognize(synthetic_small.observation(0), **kw)


def test_huge_observation_refused(small_model, monkeypatch):
    from mhdp import _resources

    monkeypatch.setattr(_resources, "memory_budget", lambda: 2**30)
    obs = {"m1": np.full(10, 2 * 10**8)}  # 2e9 features: under the data cap (2^31 - 1 per histogram), over the memory budget
    with pytest.raises(InputError, match="resample"):
        small_model.recognize(obs, 10)
    # a normal observation still runs under the same budget
    assert small_model.recognize({"m1": np.ones(10, dtype=int)}, 10, random_state=0).samples.shape == (10, small_model.n_categories_ + 1)


def test_huge_training_set_refused(monkeypatch):
    from mhdp import _resources

    monkeypatch.setattr(_resources, "memory_budget", lambda: 2**30)
    ds = Dataset(("a",), {"a": np.array([[2 * 10**9, 5], [3, 4]])}, ["o1", "o2"])
    with pytest.raises(InputError, match="resample"):
        MHDP(n_iter=1).fit(ds)


def test_a_file_lacking_a_parameter_is_refused(model_file, tmp_path):
    """One format, written in full: a file without a parameter (as files of earlier development versions were) is
    refused, not read with a guessed value."""
    meta, data = _read(model_file)
    del meta["params"]["split_merge"]
    _assert_refused(_write(tmp_path / "old.npz", None, data, raw_meta=json.dumps(meta)), "split_merge", "missing")
    meta, data = _read(model_file)
    _assert_refused(_write(tmp_path / "bad.npz", None, data, raw_meta=json.dumps(_param("split_merge", -3)(meta))))