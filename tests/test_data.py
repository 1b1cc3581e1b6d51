"""Data I/O: both layouts, resampling, and a clear error for every bad input."""

import numpy as np
import pytest

from mhdp.errors import DataError
from mhdp.data import Dataset, load_dataset, load_object, load_objects, read_count_matrix, resample_counts, validate_observation


def write(p, text):
    p.write_text(text)
    return p


def test_authors_layout(real_data_dir):
    tr = load_dataset(real_data_dir)
    assert tr.modalities == ("v", "as", "ah", "h")
    assert tr.n_objects == 17
    assert tr.dims == {"v": 25, "as": 25, "ah": 25, "h": 5}
    te = load_dataset(real_data_dir, split="test")
    assert te.n_objects == 17 and te.object_ids[0] == "object01"
    # object 10's haptic file ends in blank ",,,," rows: they hold no data
    np.testing.assert_array_equal(te.counts["h"][9], [0, 0, 0, 100, 0])
    np.testing.assert_array_equal(te.counts["h"][11], [40, 0, 10, 50, 0])
    assert load_dataset(real_data_dir / "training").n_objects == 17
    assert load_dataset(real_data_dir / "test").n_objects == 17


def test_authors_object_files(real_data_dir):
    files = sorted((real_data_dir / "test").glob("object12_*.csv"))
    name, obs = load_object(files)
    assert name == "object12" and sorted(obs) == ["ah", "as", "h", "v"]
    objs = load_objects(sorted((real_data_dir / "test").glob("object0[12]_*.csv")))
    assert [n for n, _ in objs] == ["object01", "object02"]


def test_generic_layout(tmp_path):
    write(tmp_path / "v.csv", "1,2,0\n0 3 1\n")
    write(tmp_path / "h.csv", "5,0\n0,5\n")
    write(tmp_path / "labels.csv", "0\n-1\n")
    write(tmp_path / "modalities.toml", "[v]\nweight = 2.0\nalpha0 = 0.5\nresample = 10\n[actions]\nall = ['v', 'h']\n")
    ds = load_dataset(tmp_path)
    assert set(ds.modalities) == {"v", "h"}
    np.testing.assert_array_equal(ds.counts["v"], [[1, 2, 0], [0, 3, 1]])
    np.testing.assert_array_equal(ds.labels, [0, -1])
    assert ds.settings["v"] == {"weight": 2.0, "alpha0": 0.5, "resample": 10}
    assert ds.actions == {"all": ("v", "h")}


def test_object_directory(tmp_path):
    d = tmp_path / "obj"
    d.mkdir()
    write(d / "v.csv", "1,2,3\n")
    name, obs = load_object(d, dims={"v": 3, "h": 2})
    assert name == "obj" and obs["v"].tolist() == [1, 2, 3]


def test_resampling_is_seeded_and_exact_total():
    h = np.array([[5, 0, 15], [0, 0, 0], [1, 1, 1]])
    a = resample_counts(h, 100, random_state=3)
    b = resample_counts(h, 100, random_state=3)
    np.testing.assert_array_equal(a, b)
    assert a[0].sum() == 100 and a[2].sum() == 100 and a[1].sum() == 0
    assert a[0, 1] == 0  # an empty bin stays empty


@pytest.mark.parametrize(
    "text, needle",
    [
        ("1,2,3\n1,2\n", "row 2"),          # ragged
        ("1,-2,3\n", "negative"),
        ("1,2.5,3\n", "not an integer"),
        ("1,nan,3\n", "not a finite"),
        ("1,abc,3\n", "not a number"),
        ("1,,3\n", "empty field"),
        ("1,2,3\n\n4,5,6\n", "blank row"),
        ("\n,,,\n", "no data rows"),
    ],
)
def test_bad_files(tmp_path, text, needle):
    p = write(tmp_path / "v.csv", text)
    with pytest.raises(DataError) as ei:
        read_count_matrix(p, modality="v")
    msg = str(ei.value)
    assert needle in msg and str(p) in msg and "'v'" in msg


def test_trailing_blank_rows_are_ignored(tmp_path):
    p = write(tmp_path / "h.csv", "1,2,3,4,5\n,,,,\n,,,,\n")
    assert read_count_matrix(p).shape == (1, 5)


def test_wrong_bins_and_rows(tmp_path):
    write(tmp_path / "v.csv", "1,2,3\n1,2,3\n")
    write(tmp_path / "h.csv", "1,2\n")
    with pytest.raises(DataError, match="rows"):
        load_dataset(tmp_path)
    p = write(tmp_path / "x_v.csv", "1,2\n")
    with pytest.raises(DataError, match="expected 3 bins"):
        load_object([p], dims={"v": 3})


def test_empty_object(tmp_path):
    write(tmp_path / "v.csv", "1,2,3\n0,0,0\n")
    with pytest.raises(DataError, match="empty"):
        load_dataset(tmp_path)
    with pytest.raises(DataError, match="empty"):
        validate_observation({"v": [0, 0, 0]}, {"v": 3})


def test_unknown_modality():
    with pytest.raises(DataError, match="unknown modality"):
        validate_observation({"z": [1, 2]}, {"v": 2})
    ds = Dataset(("v",), {"v": np.ones((2, 3), int)}, None)
    with pytest.raises(DataError, match="unknown modality"):
        ds.subset(modalities=["q"])


def test_in_memory_validation():
    with pytest.raises(DataError, match="NaN"):
        Dataset(("v",), {"v": np.array([[1.0, np.nan]])}, None)
    with pytest.raises(DataError, match="negative"):
        Dataset(("v",), {"v": np.array([[1, -1]])}, None)
    with pytest.raises(DataError, match="non-integer"):
        Dataset(("v",), {"v": np.array([[1.5, 1]])}, None)


def test_bad_toml(tmp_path):
    write(tmp_path / "v.csv", "1,2\n")
    write(tmp_path / "modalities.toml", "[q]\nweight = 1\n")
    with pytest.raises(DataError, match="unknown modality"):
        load_dataset(tmp_path)
    write(tmp_path / "modalities.toml", "[v]\nweight = -1\n")
    with pytest.raises(DataError, match="positive"):
        load_dataset(tmp_path)
