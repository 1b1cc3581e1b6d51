"""Raw feature tables to histograms: mhdp.rawdata.read_feature_folder, mhdp.bof.FeatureEncoder, `mhdp bof`."""

import json

import numpy as np
import pytest

from mhdp.bof import BagOfFeatures, FeatureEncoder, QuantileBins
from mhdp.cli import main
from mhdp.data import load_dataset
from mhdp.errors import DataError, InputError, ModelFileError
from mhdp.rawdata import read_feature_folder


def _write_raw(folder, n_objects=12, seed=0, skip_v=(), labels=True, objects_txt=False):
    """Vectors ``v`` (3-d, 5-14 per object, three planted groups) and measurements ``q`` (4 per object)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    v, q = [], []
    for j in range(n_objects):
        if j not in skip_v:
            for _ in range(int(rng.integers(5, 15))):
                v.append(f"o{j}," + ",".join(f"{x:.5f}" for x in rng.normal(size=3) + 3 * (j % 3)))
        q.append(f"o{j} " + " ".join(f"{x:.4f}" for x in rng.normal(size=4) + (j % 3)))
    (folder / "v.csv").write_text("\n".join(v) + "\n,,,\n")  # a trailing blank row, as spreadsheets leave
    (folder / "q.csv").write_text("\n".join(q) + "\n")
    if labels:
        (folder / "labels.csv").write_text("".join(f"o{j},{j % 3}\n" for j in range(n_objects)))
    if objects_txt:
        (folder / "objects.txt").write_text("".join(f"o{j}\n" for j in reversed(range(n_objects))))
    return folder


def test_read_feature_folder_groups_rows_by_object(tmp_path):
    raw = _write_raw(tmp_path / "raw", skip_v=(4,))
    tables, ids, labels = read_feature_folder(raw)
    assert ids == [f"o{j}" for j in range(12)]  # first appearance, modality by modality (q has o4)
    assert set(tables) == {"q", "v"} and "o4" not in tables["v"] and tables["q"]["o4"].shape == (1, 4)
    rows = [ln.split(",") for ln in (raw / "v.csv").read_text().splitlines() if ln.startswith("o0,")]
    np.testing.assert_array_equal(tables["v"]["o0"], np.array([[float(x) for x in r[1:]] for r in rows]))
    assert labels.tolist() == [j % 3 for j in range(12)]
    raw2 = _write_raw(tmp_path / "raw2", objects_txt=True)
    assert read_feature_folder(raw2)[1] == [f"o{j}" for j in reversed(range(12))]  # objects.txt sets the order


def test_encoder_is_the_library_encoders_and_survives_a_file(tmp_path):
    raw = _write_raw(tmp_path / "raw", skip_v=(4,))
    tables, ids, _ = read_feature_folder(raw)
    enc = FeatureEncoder(words={"v": 6}, quantile={"q": 4}, random_state=3).fit(tables, ids)
    out = enc.transform(tables, ids)
    # the same as BagOfFeatures / QuantileBins called by hand, with the same seed
    vec = [tables["v"].get(o, np.zeros((0, 3))) for o in ids]
    bof = BagOfFeatures({"v": 6}, random_state=3, allow_empty=True).fit({"v": vec})
    np.testing.assert_array_equal(out["v"], bof.transform({"v": vec})["v"])
    Q = np.vstack([tables["q"][o] for o in ids])
    np.testing.assert_array_equal(out["q"], QuantileBins(4).fit_transform(Q))
    assert out["v"][4].sum() == 0 and out["v"].sum(axis=1)[0] == tables["v"]["o0"].shape[0]  # o4 unobserved
    two = dict(tables, q=dict(tables["q"], o0=np.vstack([tables["q"]["o0"]] * 2)))
    with pytest.raises(DataError, match="object 'o0' has 2 rows"):  # the library's own check, without files
        FeatureEncoder(words={"v": 6}, quantile={"q": 4}).fit(two, ids)
    back = FeatureEncoder.load(enc.save(tmp_path / "enc.npz"))
    for m, c in back.transform(tables, ids).items():
        np.testing.assert_array_equal(c, out[m])
    again = FeatureEncoder(words={"v": 6}, quantile={"q": 4}, random_state=3).fit(tables, ids).transform(tables, ids)
    np.testing.assert_array_equal(again["v"], out["v"])  # the seed decides the codebook


def test_cli_fit_transform_gives_a_dataset_mhdp_fits(tmp_path, capsys):
    raw = _write_raw(tmp_path / "raw")
    enc = tmp_path / "enc.npz"
    assert main(["bof", "fit", str(raw), "-o", str(enc), "--words", "v=6", "--quantile", "q=4", "--seed", "3"]) == 0
    assert "fitted on 12 objects" in capsys.readouterr().err
    ds_dir = tmp_path / "ds"
    assert main(["bof", "transform", str(enc), str(raw), "-o", str(ds_dir)]) == 0
    ds = load_dataset(ds_dir)
    tables, ids, labels = read_feature_folder(raw)
    ref = FeatureEncoder(words={"v": 6}, quantile={"q": 4}, random_state=3).fit(tables, ids).transform(tables, ids)
    assert list(ds.object_ids) == ids and ds.labels.tolist() == labels.tolist()
    for m in ("v", "q"):
        np.testing.assert_array_equal(ds.counts[m], ref[m])
    # new objects (one without vectors) through the training encoder, then into a fitted model
    new = _write_raw(tmp_path / "new", n_objects=5, seed=9, skip_v=(2,), labels=False)
    assert main(["bof", "transform", str(enc), str(new), "-o", str(tmp_path / "nd")]) == 0
    assert "not observed: v 1" in capsys.readouterr().err
    nd = load_dataset(tmp_path / "nd")
    assert nd.counts["v"][2].sum() == 0 and nd.counts["v"][0].sum() > 0
    assert nd.labels is None or (nd.labels == -1).all()
    assert main(["fit", str(ds_dir), "-o", str(tmp_path / "m.npz"), "--iterations", "25", "-q"]) == 0
    assert main(["recognize", str(tmp_path / "m.npz"), str(tmp_path / "nd"), "--samples", "100"]) == 0


@pytest.mark.parametrize("edit, needle", [
    (lambda d: (d / "v.csv").write_text("o0,1,2,3\no1,1,nan,3\n"), "row 2, modality 'v': column 3: 'nan' is not a finite"),
    (lambda d: (d / "v.csv").write_text("o0,1,2,3\no1,1,2\n"), "row 2, modality 'v': has 2 values, the first row has 3"),
    (lambda d: (d / "v.csv").write_text("o0,1,2,3\no1,1,x,3\n"), "column 3: 'x' is not a number"),
    (lambda d: (d / "v.csv").write_text("o0,1,2,3\n,1,2,3\n"), "row 2, modality 'v': empty field in column 1"),
    (lambda d: (d / "v.csv").write_text("o0,1,2,3\n\no1,1,2,3\n"), "blank row 2 between data rows"),
    (lambda d: (d / "v.csv").write_text("o0\n"), "expected an object id and at least one value"),
    (lambda d: (d / "q.csv").write_text((d / "q.csv").read_text() + "o0 1 2 3 4\n"),
     "row 13, modality 'q': object 'o0' has a second row (first on row 1)"),
    (lambda d: (d / "labels.csv").write_text("o0,1\nzz,2\n"), "object 'zz' has a label but no feature vectors"),
    (lambda d: (d / "labels.csv").write_text("o0,one\n"), "expected 'object_id, integer label'"),
    (lambda d: (d / "objects.txt").write_text("o0\no1\n"), "is not in objects.txt"),
    (lambda d: (d / "notes.txt").write_text("hello"), "is not a <modality>.csv feature table"),
])
def test_bad_raw_folders_are_one_clear_line(tmp_path, capsys, edit, needle):
    raw = _write_raw(tmp_path / "raw")
    edit(raw)
    assert main(["bof", "fit", str(raw), "-o", str(tmp_path / "enc.npz"), "--quantile", "q=4"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhdp: error:") and needle in err and "Traceback" not in err, err
    assert not (tmp_path / "enc.npz").exists()


def test_bad_settings_and_files(tmp_path, capsys):
    raw = _write_raw(tmp_path / "raw")
    enc = tmp_path / "enc.npz"
    for argv, needle in [(["--words", "zz=4", "--quantile", "q=4"], "words names modality 'zz'"),
                         (["--words", "v=4"], "modality 'q' has neither"),
                         (["--quantile", "q=1"], "at least 2 bins"),
                         (["--words", "v=4,q=3", "--quantile", "q=4"], "both words and quantile")]:
        assert main(["bof", "fit", str(raw), "-o", str(enc)] + argv) == 2
        assert needle in capsys.readouterr().err
    assert main(["bof", "fit", str(raw), "-o", str(enc), "--words", "5", "--quantile", "q=4"]) == 0
    # transform: a modality the encoder does not know, rows of another length, an output folder in the way
    other = _write_raw(tmp_path / "other")
    (other / "h.csv").write_text("o0,1\n")
    assert main(["bof", "transform", str(enc), str(other), "-o", str(tmp_path / "x")]) == 2
    assert "unknown modality" in capsys.readouterr().err and not (tmp_path / "x").exists()
    (other / "h.csv").unlink()
    (other / "v.csv").write_text("o0,1,2\n")
    assert main(["bof", "transform", str(enc), str(other), "-o", str(tmp_path / "x")]) == 2
    assert "rows of 2 values, the encoder was fitted on 3" in capsys.readouterr().err
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    assert main(["bof", "transform", str(enc), str(raw), "-o", str(busy)]) == 2
    assert "not an empty folder" in capsys.readouterr().err and sorted(p.name for p in busy.iterdir()) == ["keep.txt"]
    # an encoder file that is not one: missing, tampered metadata, an object array (pickle) inside
    assert main(["bof", "transform", str(tmp_path / "none.npz"), str(raw), "-o", str(tmp_path / "y")]) == 2
    assert "no such feature-encoder file" in capsys.readouterr().err
    with np.load(enc, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays.pop("meta")))
    for bad_meta, extra, needle in [
        (dict(meta, format_version=9), {}, "format version 9"),
        (dict(meta, modalities=[dict(meta["modalities"][0], dim=7), meta["modalities"][1]]), {}, "not 7"),
        (meta, {"evil": np.array([{"a": 1}], dtype=object)}, "not an mhdp feature-encoder file"),
    ]:
        np.savez(tmp_path / "bad.npz", meta=np.array(json.dumps(bad_meta)), **arrays, **extra)
        with pytest.raises(ModelFileError, match=needle):
            FeatureEncoder.load(tmp_path / "bad.npz")
    assert not (tmp_path / "y").exists()


def test_the_output_folder_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    from mhdp import util

    files = {"a.csv": "1\n", "b.csv": "2\n", "c.csv": "3\n"}
    real_open = open
    calls = {"n": 0}

    def failing_open(path, *a, **k):
        if str(path).endswith("b.csv"):
            calls["n"] += 1
            raise OSError(28, "No space left on device")
        return real_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", failing_open)
    with pytest.raises(InputError, match="No space left"):
        util.write_folder_atomically(tmp_path / "out", files)
    monkeypatch.undo()
    assert calls["n"] == 1 and not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out")] == []  # no temporary folder left
    util.write_folder_atomically(tmp_path / "out", files)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.csv", "b.csv", "c.csv"]
    with pytest.raises(InputError, match="not an empty folder"):  # and it is never overwritten
        util.write_folder_atomically(tmp_path / "out", files)
    with pytest.raises(DataError, match="no such file or directory"):
        read_feature_folder(tmp_path / "absent")


def test_the_fast_reader_agrees_with_the_checked_one():
    """Whatever the fast path accepts, the row-by-row reader reads the same; what it declines, that one judges."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from mhdp.rawdata import _feature_rows_checked, _feature_rows_fast

    good = ["1", "-2.5", "+.5", "3.", "1e3", "2E-2", " 4 ", "7", "0"]
    token = st.sampled_from(good * 4 + ["nan", "inf", "1_0", "", "x", "1e400", "0x1", "--1", "1.2.3"])
    oid = st.sampled_from(["o1", "o2", "o1", "o2", "obj 3", "", " o4", "o\u200b5"])
    row = st.tuples(oid, st.lists(token, min_size=2, max_size=2)).map(lambda t: ",".join([t[0], *t[1]]))
    text = st.lists(st.one_of(row, st.sampled_from(["", ",,,", "o1 1 2", "o9,1,2,3"])), min_size=1, max_size=6).map(
        lambda rows: "\n".join(rows) + "\n")

    @given(text)
    @settings(max_examples=400, deadline=None)
    def check(t):
        fast = _feature_rows_fast(t)
        if fast is None:
            return
        ids, rows, X = _feature_rows_checked(t, "f.csv", "v")  # must not raise when the fast path accepted
        assert fast[0] == ids and fast[1] == rows and np.array_equal(fast[2], X)

    check()
    clean = "a,1,2\nb,3,4e1\n,,\n"
    assert _feature_rows_fast(clean) is not None  # the common case does take the fast path


def test_bof_fit_with_a_model_is_the_three_steps_in_one(tmp_path, capsys):
    """Raw features to a model in one command: the same encoder and the same model as bof fit, bof transform and fit
    with the same seed, written as a set."""
    from mhdp.model import MHDP

    raw = _write_raw(tmp_path / "raw", skip_v=(4,))
    assert main(["bof", "fit", str(raw), "-o", str(tmp_path / "e.npz"), "--words", "v=6", "--quantile", "q=4",
                 "--model", str(tmp_path / "m.npz"), "--iterations", "20", "--seed", "3"]) == 0
    assert "fitted the MHDP" in capsys.readouterr().err
    assert main(["bof", "fit", str(raw), "-o", str(tmp_path / "e2.npz"), "--words", "v=6", "--quantile", "q=4",
                 "--seed", "3", "-q"]) == 0
    assert main(["bof", "transform", str(tmp_path / "e2.npz"), str(raw), "-o", str(tmp_path / "d"), "-q"]) == 0
    assert main(["fit", str(tmp_path / "d"), "-o", str(tmp_path / "m2.npz"), "--iterations", "20", "--seed", "3",
                 "-q"]) == 0
    one, three = MHDP.load(tmp_path / "m.npz"), MHDP.load(tmp_path / "m2.npz")
    np.testing.assert_array_equal(one.category_counts_, three.category_counts_)
    assert one.variables_ == three.variables_ == {"v": None, "q": 4}
    np.testing.assert_array_equal(one.training_labels_, three.training_labels_)
    a, b = FeatureEncoder.load(tmp_path / "e.npz"), FeatureEncoder.load(tmp_path / "e2.npz")
    tables, ids, _ = read_feature_folder(raw)
    for m, c in a.transform(tables, ids).items():
        np.testing.assert_array_equal(c, b.transform(tables, ids)[m])
    # a model target that cannot be written is refused before anything is fitted or written
    assert main(["bof", "fit", str(raw), "-o", str(tmp_path / "e3.npz"), "--model", str(tmp_path / "no" / "m.npz"),
                 "-q"]) == 2
    assert not (tmp_path / "e3.npz").exists()
