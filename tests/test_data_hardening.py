"""Issue 9, data loading: every bad folder, file, id, number or setting gives one clear DataError.

Each test is one class of defect, parametrised over its instances. Every folder is built in
``tmp_path``: nothing here needs ../shared.
"""

import os
import warnings

import numpy as np
import pytest

from mhdp._validation import check_name, printable, unsafe_char
from mhdp.data import (
    LAYOUTS,
    MAX_COUNT,
    MAX_RESAMPLE,
    MAX_SETTING,
    Dataset,
    MissingModalityWarning,
    load_dataset,
    load_object,
    load_objects,
    read_count_matrix,
    resample_counts,
    validate_observation,
)
from mhdp.errors import DataError, InputError


def write(p, text, mode="w"):
    p.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text, encoding="utf-8")
    return p


def generic(d, extra=()):
    """A valid generic folder: modalities v (3 bins) and h (2 bins), 2 objects."""
    write(d / "v.csv", "1,2,0\n0,3,1\n")
    write(d / "h.csv", "5,0\n0,5\n")
    for name, text in extra:
        write(d / name, text)
    return d


def authors_training(d):
    write(d / "vdata.csv", "1,2,0\n0,3,1\n")
    write(d / "hdata.csv", "5,0\n0,5\n")
    return d


def object_files(d, skip=()):
    for o in ("object01", "object02"):
        for m, row in (("v", "1,2,0"), ("h", "5,0")):
            if (o, m) not in skip:
                write(d / f"{o}_{m}.csv", row + "\n")
    return d


def raises(fn, *needles):
    """Call fn, expect a one-line DataError holding every needle; return the message."""
    with pytest.raises(DataError) as ei:
        fn()
    msg = str(ei.value)
    assert "\n" not in msg, msg
    for n in needles:
        assert str(n) in msg, (n, msg)
    return msg


# ---------------------------------------------------------------------------
# Layout guessing
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, files",
    [
        # a generic folder with one *data.csv used to become the authors' layout, dropping the rest
        (lambda d: generic(d, [("vdata.csv", "1,1\n2,2\n")]), ["vdata.csv", "v.csv"]),
        (lambda d: generic(d, [("hdata.csv", "1,1\n2,2\n"), ("labels.csv", "0\n1\n")]), ["hdata.csv", "labels.csv"]),
        (lambda d: authors_training(d) and write(d / "modalities.toml", "[v]\nweight = 2\n"), ["modalities.toml"]),
        (lambda d: authors_training(d) and write(d / "objects.txt", "a\nb\n"), ["objects.txt", "vdata.csv"]),
        # any x_y.csv used to switch to the object-file layout
        (lambda d: generic(d, [("sound_shake.csv", "1,1\n2,2\n")]), ["sound_shake.csv", "v.csv"]),
        (lambda d: object_files(d) and write(d / "labels.csv", "0\n1\n"), ["labels.csv", "object01_v.csv"]),
        (lambda d: object_files(d) and authors_training(d), ["vdata.csv", "object01_h.csv"]),
        # an authors' root with other data next to training/ and test/
        (lambda d: authors_training(d / "training") and generic(d), ["training/", "v.csv"]),
        (lambda d: object_files(d / "test") and write(d / "labels.csv", "0\n"), ["labels.csv"]),
    ],
)
def test_auto_layout_refuses_mixtures(tmp_path, make, files):
    d = tmp_path / "data"
    d.mkdir()
    make(d)
    msg = raises(lambda: load_dataset(d), str(d), "layout=", "--layout", *[f for f in files if not f.endswith("/")])
    assert "cannot tell the layout" in msg


@pytest.mark.parametrize(
    "make, layout, split, expect",
    [
        (lambda d: generic(d, [("vdata.csv", "1,1\n2,2\n")]), "generic", None, ("h", "v", "vdata")),
        (lambda d: generic(d, [("sound_shake.csv", "1,1\n2,2\n"), ("labels.csv", "0\n1\n")]), "generic", None,
         ("h", "sound_shake", "v")),
        (authors_training, "authors", None, ("v", "h")),
        (authors_training, "auto", "training", ("v", "h")),
        (authors_training, "generic", None, ("hdata", "vdata")),
        (object_files, "objects", None, ("v", "h")),
        (object_files, "authors", "test", ("v", "h")),
        (lambda d: authors_training(d / "training") and object_files(d / "test"), "authors", "test", ("v", "h")),
        (lambda d: authors_training(d / "training") and object_files(d / "test"), "auto", None, ("v", "h")),
        # README, LICENSE and hidden files are ignored in every layout
        (lambda d: generic(d, [("README.md", "x"), (".DS_Store", "x"), ("LICENSE", "x")]), "auto", None, ("h", "v")),
        (lambda d: authors_training(d) and write(d / "README", "x"), "auto", None, ("v", "h")),
        (lambda d: object_files(d) and write(d / "readme.txt", "x"), "auto", None, ("v", "h")),
    ],
)
def test_explicit_layout_reads_what_auto_refuses(tmp_path, make, layout, split, expect):
    d = tmp_path / "data"
    d.mkdir()
    make(d)
    ds = load_dataset(d, split=split, layout=layout)
    assert ds.modalities == expect
    assert ds.n_objects == 2
    assert ds.layout in ("generic", "authors", "objects")


@pytest.mark.parametrize(
    "make, layout, needles",
    [
        # extra files the authors' layout does not have are refused, not ignored
        (lambda d: authors_training(d) and write(d / "extra.csv", "1\n1\n"), "authors", ["extra.csv", "unexpected"]),
        (lambda d: authors_training(d / "training") and write(d / "training" / "notes.txt", "x"), "auto",
         ["notes.txt", "training folder"]),
        (lambda d: authors_training(d / "training") and write(d / "training" / "x_v.csv", "1,1\n"), "auto",
         ["x_v.csv", "training folder"]),
        (lambda d: object_files(d / "test") and write(d / "test" / "extra.csv", "1,2,0\n"), "authors",
         ["extra.csv", "test folder"]),
        (lambda d: object_files(d) and write(d / "vdata.csv", "1,2,0\n"), "authors",
         ["vdata.csv", "object01_v.csv", "either training files"]),
        (lambda d: object_files(d) and write(d / "notes.txt", "x"), "objects", ["notes.txt", "unexpected"]),
        (lambda d: generic(d) and write(d / "labels.txt", "0\n1\n"), "generic", ["labels.txt", "unexpected"]),
        (lambda d: generic(d) and (d / "sub").mkdir(), "generic", ["sub/", "unexpected"]),
        (lambda d: generic(d) and write(d / "notes.txt", "x"), "auto", ["notes.txt", "not part of any layout"]),
        (lambda d: authors_training(d / "training"), "auto", ["no test/ folder"]),
    ],
)
def test_unknown_files_are_refused(tmp_path, make, layout, needles):
    d = tmp_path / "data"
    d.mkdir()
    make(d)
    split = "test" if "no test/ folder" in needles or "test folder" in needles else None
    raises(lambda: load_dataset(d, split=split, layout=layout), str(d), *needles)


def test_auto_object_files_with_several_rows_suggest_generic(tmp_path):
    d = tmp_path / "data"
    write(d / "sound_shake.csv", "1,2\n3,4\n")
    write(d / "sound_hit.csv", "1,2\n3,4\n")
    raises(lambda: load_dataset(d), str(d / "sound_hit.csv"), "holds 2 histograms", "layout='generic'", "--layout")
    assert load_dataset(d, layout="generic").modalities == ("sound_hit", "sound_shake")


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"layout": "Generic"}, "layout must be one of"),
        ({"layout": None}, "layout must be one of"),
        ({"split": "train"}, "split must be"),
        ({"split": "test"}, "split='test' was asked for, but this is the authors' training folder"),
    ],
)
def test_layout_and_split_arguments(tmp_path, kwargs, needle):
    d = authors_training(tmp_path / "training")
    raises(lambda: load_dataset(d, **kwargs), str(d), needle)
    assert set(LAYOUTS) == {"auto", "generic", "authors", "objects"}


# ---------------------------------------------------------------------------
# Broken, looping symlinks and special files
# ---------------------------------------------------------------------------


def _broken(p):
    os.symlink(p.parent / "does-not-exist.csv", p)


def _loop(p):
    os.symlink(p.name, p)  # points at itself


def _fifo(p):
    os.mkfifo(p)


@pytest.mark.parametrize("fault, needle", [(_broken, "broken symbolic link"), (_loop, "symbolic link loop"),
                                           (_fifo, "not a regular file")])
@pytest.mark.parametrize(
    "make, name, layout",
    [
        (generic, "a.csv", "generic"),
        (generic, "v.csv", "auto"),
        (generic, "labels.csv", "generic"),
        (generic, "modalities.toml", "generic"),
        (generic, "objects.txt", "generic"),
        (authors_training, "asdata.csv", "authors"),
        (object_files, "object03_v.csv", "objects"),
        (lambda d: authors_training(d / "training"), "training/hdata.csv", "auto"),
    ],
)
def test_bad_links_and_special_files_are_named(tmp_path, make, name, layout, fault, needle):
    if fault is _fifo and not hasattr(os, "mkfifo"):
        pytest.skip("no FIFOs on this system")
    d = tmp_path / "data"
    d.mkdir()
    make(d)
    p = d / name
    if p.exists():
        p.unlink()  # a modality file replaced by the fault
    fault(p)
    raises(lambda: load_dataset(d, layout=layout), str(p), needle)


@pytest.mark.parametrize("fault, needle", [(_broken, "broken symbolic link"), (_loop, "symbolic link loop"),
                                           (_fifo, "not a regular file")])
def test_bad_links_among_object_files(tmp_path, fault, needle):
    f = tmp_path / "obj_v.csv"
    fault(f)
    raises(lambda: load_object([f]), str(f), needle)
    d = tmp_path / "objdir"
    write(d / "v.csv", "1,2,3\n")
    fault(d / "h.csv")
    raises(lambda: load_object(d), str(d / "h.csv"), needle)
    raises(lambda: read_count_matrix(f, modality="v"), str(f), needle)


def test_a_good_symlink_is_followed(tmp_path):
    d = generic(tmp_path / "data")
    write(tmp_path / "elsewhere.csv", "1,1\n2,2\n")
    os.symlink(tmp_path / "elsewhere.csv", d / "s.csv")
    assert load_dataset(d).modalities == ("h", "s", "v")


# ---------------------------------------------------------------------------
# Object ids
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, needles",
    [
        ("a\nb\na\n", ["rows 1 and 3", "'a'", "twice"]),
        ("a\n  b \nb\n", ["rows 2 and 3", "'b'"]),
        ("a\n\nb\n", ["blank row 2", "row 3"]),
        ("\na\nb\n", ["blank row 1"]),
        ("a\nb\x1b[31m\n", ["row 2", "U+001B", "b\\x1b[31m"]),
        ("a\nb\u202ec\n", ["row 2", "U+202E"]),
        ("a\nb\tc\n", ["row 2", "U+0009"]),
        ("a\nb\nc\n", ["names 3 objects, the data has 2"]),
    ],
)
def test_objects_txt_ids(tmp_path, text, needles):
    d = generic(tmp_path / "data", [("objects.txt", text)])
    msg = raises(lambda: load_dataset(d), str(d / "objects.txt"), *needles)
    assert "\x1b" not in msg and "\u202e" not in msg


@pytest.mark.parametrize("text", ["a\nb\n", "\ufeffa\nb\n", "a\r\nb\r\n", " a \nb\n\n\n"])
def test_objects_txt_good(tmp_path, text):
    d = generic(tmp_path / "data", [("objects.txt", text)])
    assert load_dataset(d).object_ids == ["a", "b"]


@pytest.mark.parametrize(
    "ids, needles",
    [
        (["a", "a"], ["rows 1 and 2", "twice"]),
        (["a", ""], ["row 2", "empty"]),
        (["a", "x\x1b]0;pwn\x07"], ["row 2", "U+001B"]),
        (["a", None], ["row 2", "must be a string"]),
        ("ab", ["list of strings"]),
    ],
)
def test_in_memory_ids(ids, needles):
    raises(lambda: Dataset(("v",), {"v": np.ones((2, 2), int)}, ids), "<memory>", *needles)


def test_object_file_names_are_checked(tmp_path):
    f = write(tmp_path / "evil\x1b[2J_v.csv", "1,2\n")
    msg = raises(lambda: load_object([f]), "U+001B", "object id")
    assert "\x1b" not in msg
    d = tmp_path / "data"
    d.mkdir()
    os.rename(f, d / f.name)
    write(d / "good_v.csv", "1,1\n")
    msg = raises(lambda: load_dataset(d), "U+001B")
    assert "\x1b" not in msg
    a, b = write(tmp_path / "a" / "x" / "v.csv", "1,2\n"), write(tmp_path / "b" / "x" / "v.csv", "1,2\n")
    raises(lambda: load_objects([a.parent, b.parent]), "two objects are named 'x'", str(b.parent))


@pytest.mark.parametrize(
    "text, expect",
    [("plain", "plain"), ("a\x1b[31mb", "a\\x1b[31mb"), ("\u202eabc", "\\u202eabc"), ("l1\nl2", "l1\\x0al2"),
     ("tab\t", "tab\\x09"), ("\x9b", "\\x9b"), (7, "7"), ("ünï ćödé 日本", "ünï ćödé 日本")],
)
def test_printable(text, expect):
    assert printable(text) == expect
    assert unsafe_char(printable(text)) is None
    if expect == str(text):
        assert check_name("object id", text) == str(text)
    else:
        with pytest.raises(InputError, match="U\\+"):
            check_name("object id", text)


# ---------------------------------------------------------------------------
# Missing object files
# ---------------------------------------------------------------------------


def test_missing_object_files_are_recorded_and_warned(tmp_path):
    d = object_files(tmp_path / "test", skip={("object02", "h")})
    with pytest.warns(MissingModalityWarning) as rec:
        ds = load_dataset(d)
    assert len(rec) == 1
    assert "object02 (h)" in str(rec[0].message) and str(d) in str(rec[0].message)
    assert ds.missing == [("object02", "h")]
    assert ds.observed_modalities(0) == ("v", "h")
    assert ds.observed_modalities(1) == ("v",)
    np.testing.assert_array_equal(ds.counts["h"][1], [0, 0])
    # the record survives subset and resampling (zero stays zero)
    assert ds.resampled({"v": 10, "h": 10}, random_state=0).missing == [("object02", "h")]
    assert ds.subset(objects=[1]).missing == [("object02", "h")]


def test_modality_absent_from_every_file_with_dims(tmp_path):
    d = object_files(tmp_path / "test")
    with pytest.warns(MissingModalityWarning, match="object01 \\(as\\); object02 \\(as\\)"):
        ds = load_dataset(d, dims={"v": 3, "as": 4, "h": 2})
    assert ds.modalities == ("v", "as", "h") and ds.dims == {"v": 3, "as": 4, "h": 2}
    assert ds.missing == [("object01", "as"), ("object02", "as")]
    # with dims, a file of another size or an unknown modality is named
    raises(lambda: load_dataset(d, dims={"v": 4, "h": 2}), str(d / "object01_v.csv"), "expected 4 bins", "'v'")
    raises(lambda: load_dataset(d, dims={"v": 3}), str(d / "object01_h.csv"), "unknown modality", "'h'")


def test_complete_data_warns_nothing(tmp_path):
    d = object_files(tmp_path / "test")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = load_dataset(d)
        g = load_dataset(generic(tmp_path / "g"))
    assert ds.missing == [] and g.missing == []
    assert g.observed_modalities(1) == ("h", "v")
    with pytest.raises(InputError):
        g.observed_modalities(2)


# ---------------------------------------------------------------------------
# Side files: encodings, directories, BOM
# ---------------------------------------------------------------------------

SIDE_GOOD = {"labels.csv": "0\n1\n", "modalities.toml": "[v]\nweight = 2.0\n", "objects.txt": "a\nb\n"}


@pytest.mark.parametrize("name", sorted(SIDE_GOOD))
@pytest.mark.parametrize("fault, needle", [("latin1", "not UTF-8"), ("dir", "is a directory")])
def test_bad_side_files(tmp_path, name, fault, needle):
    d = generic(tmp_path / "data")
    p = d / name
    if fault == "dir":
        p.mkdir()
    else:
        write(p, SIDE_GOOD[name].replace("a", "\xe9").encode("latin-1") + b"\xff\n")
    raises(lambda: load_dataset(d, layout="generic"), str(p), needle)


@pytest.mark.parametrize("name", sorted(SIDE_GOOD))
def test_bom_in_side_files(tmp_path, name):
    d = generic(tmp_path / "data", [(name, "\ufeff" + SIDE_GOOD[name])])
    ds = load_dataset(d)
    assert {"labels.csv": lambda: ds.labels.tolist() == [0, 1], "modalities.toml": lambda: ds.settings["v"] == {"weight": 2.0},
            "objects.txt": lambda: ds.object_ids == ["a", "b"]}[name]()


def test_count_file_not_utf8(tmp_path):
    p = write(tmp_path / "v.csv", b"1,2\xff\n")
    raises(lambda: read_count_matrix(p, modality="v"), str(p), "not UTF-8", "'v'")


# ---------------------------------------------------------------------------
# Numbers in count files and labels
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "row, col, needle",
    [
        ("1,1e30,3", 2, "exceeds the maximum"),
        ("1,2,99999999999999999999", 3, "exceeds the maximum"),
        ("9" * 5000 + ",1,1", 1, "exceeds the maximum"),
        ("1,1e400,1", 2, "exceeds the maximum"),
        (f"1,{MAX_COUNT + 1},1", 2, "exceeds the maximum"),
        (f"{MAX_COUNT},1,0", 2, "sum to more than"),
        (",".join(["2000000000"] * 3), 2, "sum to more than"),
        (",".join(["2147483647"] * 3), 2, "sum to more than"),
        ("9223372036854775807,9223372036854775807,1", 1, "exceeds the maximum"),  # the sum wraps int64
        ("1,-inf,1", 2, "not a finite"),
        ("1,1_000,1", 2, "not a number"),
        ("1,0x10,1", 2, "not a number"),
        ("1,-1e30,1", 2, "negative"),
    ],
)
def test_huge_counts_in_files(tmp_path, row, col, needle):
    p = write(tmp_path / "v.csv", "1,1,1\n" + row + "\n")
    msg = raises(lambda: read_count_matrix(p, modality="v"), str(p), "row 2", f"column {col}", "'v'", needle)
    assert len(msg) < 400
    d = tmp_path / "data"
    d.mkdir()
    os.rename(p, d / "v.csv")
    raises(lambda: load_dataset(d), str(d / "v.csv"), "row 2", f"column {col}", "'v'")


def test_counts_at_the_cap_are_accepted(tmp_path):
    p = write(tmp_path / "v.csv", f"{MAX_COUNT},0\n{MAX_COUNT - 5},5\n2.0,1e3\n")
    np.testing.assert_array_equal(read_count_matrix(p), [[MAX_COUNT, 0], [MAX_COUNT - 5, 5], [2, 1000]])


@pytest.mark.parametrize("label, needle", [("99999999999999999999", "out of range"), ("-2", "out of range"),
                                           ("1e3", "not an integer"), ("1.5", "not an integer")])
def test_bad_labels(tmp_path, label, needle):
    d = generic(tmp_path / "data", [("labels.csv", f"0\n{label}\n")])
    raises(lambda: load_dataset(d), str(d / "labels.csv"), "row 2", needle)


# ---------------------------------------------------------------------------
# modalities.toml settings and actions
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "toml, needles",
    [
        ("[v]\nweight = inf\n", ["weight", "'v'"]),
        ("[v]\nweight = nan\n", ["weight", "'v'"]),
        ("[v]\nweight = 0\n", ["weight", "positive"]),
        ("[v]\nweight = 1e300\n", ["weight", "at most"]),
        (f"[v]\nalpha0 = {MAX_SETTING * 2}\n", ["alpha0", "at most"]),
        ("[h]\nalpha0 = -1.0\n", ["alpha0", "'h'"]),
        ("[v]\nalpha0 = true\n", ["alpha0"]),
        ("[v]\nweight = '1'\n", ["weight"]),
        ("[v]\nresample = 0\n", ["resample"]),
        ("[v]\nresample = 1.5\n", ["resample", "integer"]),
        ("[v]\nresample = 100.0\n", ["resample", "integer"]),
        ("[v]\nresample = true\n", ["resample"]),
        (f"[v]\nresample = {MAX_RESAMPLE + 1}\n", ["resample", str(MAX_RESAMPLE)]),
        ("[v]\nbins = 3\n", ["unknown setting"]),
        ("[actions]\nshake = ['v', 'v']\n", ["shake", "twice"]),
        ("[actions]\nshake = []\n", ["shake", "no modality"]),
        ("[actions]\nshake = ['v', 'q']\n", ["shake", "'q'"]),
        ("[actions]\nshake = [1]\n", ["shake", "strings"]),
        ("[actions]\nshake = 3\n", ["shake"]),
        ("actions = 3\n", ["[actions] must be a table"]),
        ("[v]\nweight = 1\nweight = 2\n", ["not valid TOML"]),
    ],
)
def test_bad_settings(tmp_path, toml, needles):
    d = generic(tmp_path / "data", [("modalities.toml", toml)])
    raises(lambda: load_dataset(d), str(d / "modalities.toml"), *needles)


def test_good_settings_are_kept_as_numbers(tmp_path):
    d = generic(tmp_path / "data", [("modalities.toml",
                                     f"[v]\nweight = 2\nalpha0 = {MAX_SETTING:g}\nresample = {MAX_RESAMPLE}\n"
                                     "[actions]\nall = ['v', 'h']\nlook = 'v'\n")])
    ds = load_dataset(d)
    assert ds.settings == {"v": {"weight": 2.0, "alpha0": MAX_SETTING, "resample": MAX_RESAMPLE}}
    assert ds.actions == {"all": ("v", "h"), "look": ("v",)}


# ---------------------------------------------------------------------------
# In-memory arrays: Dataset, validate_observation, resample_counts
# ---------------------------------------------------------------------------

BAD_ROWS = [
    ([[1, 2], [3]], "ragged"),
    (np.array([[True, False]]), "numbers"),
    (np.array([["1", "2"]]), "numbers"),
    (np.array([[1, 2 ** 63]], dtype=np.uint64), "exceeds the maximum"),
    (np.array([[1.0, 1e30]]), "exceeds the maximum"),
    (np.array([[1.0, np.inf]]), "infinite"),
    (np.array([[1, -1]]), "negative"),
    (np.array([[1.0, 0.5]]), "non-integer"),
    (np.array([[MAX_COUNT, MAX_COUNT]]), "sum to more than"),
    (np.array([[2 ** 62, 2 ** 62]], dtype=np.int64), "exceeds the maximum"),
    (np.array([[1, 10 ** 20]], dtype=object), "exceeds the maximum"),
    (np.array([[1, True]], dtype=object), "not a count"),
]


@pytest.mark.parametrize("arr, needle", BAD_ROWS)
def test_in_memory_counts(arr, needle):
    raises(lambda: Dataset(("v",), {"v": arr}, None), "<memory>", "'v'", needle)
    raises(lambda: Dataset(("v",), {"v": arr}, None, source="mine.csv"), "mine.csv", needle)


@pytest.mark.parametrize("arr, needle", BAD_ROWS)
def test_validate_observation_numbers(arr, needle):
    hist = arr if isinstance(arr, list) else arr[0]  # the ragged instance stays a ragged nested list
    raises(lambda: validate_observation({"v": hist}, {"v": 2}, source="new.csv"), "new.csv", "'v'", needle)


@pytest.mark.parametrize("arr, needle", BAD_ROWS[1:])
def test_resample_counts_checks_input(arr, needle):
    raises(lambda: resample_counts(arr, 10, random_state=0), needle)


@pytest.mark.parametrize(
    "kwargs, needles",
    [
        ({"modalities": ("v", "v")}, ["twice"]),
        ({"modalities": ("v\x1b",)}, ["modality name", "U+001B"]),
        ({"modalities": ()}, ["at least one modality"]),
        ({"modalities": "v"}, ["tuple of names"]),
        ({"counts": {"v": np.ones((0, 2), int)}}, ["no objects"]),
        ({"counts": {"v": np.ones(3, int)}}, ["2-D"]),
        ({"counts": {"v": np.ones((2, 0), int)}}, ["no bins"]),
        ({"counts": [[1, 2]]}, ["counts must map"]),
        ({"labels": [0, 1, 2]}, ["labels must be 2 integers"]),
        ({"labels": [0.0, 1.0]}, ["labels must be 2 integers"]),
        ({"labels": [True, False]}, ["labels must be 2 integers"]),
        ({"labels": [0, -5]}, ["row 2", "out of range"]),
        ({"labels": [0, 10 ** 20]}, ["labels must be 2 integers"]),
        ({"settings": {"v": {"weight": float("nan")}}}, ["weight", "'v'"]),
        ({"settings": {"v": {"resample": 10 ** 9}}}, ["resample"]),
        ({"settings": {"q": {"weight": 1.0}}}, ["unknown modality", "'q'"]),
        ({"actions": {"a": ("v", "v")}}, ["twice"]),
        ({"actions": {"a": ()}}, ["no modality"]),
    ],
)
def test_in_memory_dataset_fields(kwargs, needles):
    base = {"modalities": ("v",), "counts": {"v": np.ones((2, 2), int)}, "object_ids": None}
    base.update(kwargs)
    if "modalities" in kwargs and isinstance(kwargs["modalities"], tuple) and kwargs["modalities"]:
        base["counts"] = {m: np.ones((2, 2), int) for m in kwargs["modalities"]}
    raises(lambda: Dataset(**base), "<memory>", *needles)


def test_in_memory_good_dataset_is_unchanged():
    counts = {"v": np.array([[1, 0], [0, 2]], dtype=np.uint8), "h": np.array([[1.0, 0.0], [0.0, 0.0]])}
    ds = Dataset(("v", "h"), counts, ["a", 7], labels=[0, -1], settings={"v": {"weight": 2}}, actions={})
    assert ds.counts["v"].dtype == np.int64 and ds.counts["h"].dtype == np.int64
    assert ds.object_ids == ["a", "7"] and ds.actions is None
    assert ds.missing == [("7", "h")] and ds.observed_modalities(1) == ("v",)
    assert ds.settings == {"v": {"weight": 2.0}}


def test_validate_observation_good_and_bad_arguments():
    out = validate_observation({"v": [MAX_COUNT, 0]}, {"v": 2})
    assert out["v"].tolist() == [MAX_COUNT, 0]
    raises(lambda: validate_observation([1, 2], {"v": 2}, source="x"), "x", "must map")
    raises(lambda: validate_observation({"v": [1, 2]}, [2], source="x"), "x", "dims must map")
    raises(lambda: resample_counts([[1, 2]], MAX_RESAMPLE + 1), "resample count")
    raises(lambda: resample_counts([[1, 2]], True), "resample count")
