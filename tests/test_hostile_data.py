"""Hostile data, encoder files and raw features (issue 24): every case a row of a parametrised table.

Names read from any file pass the one check of names read from a folder (``check_modality_name``); a crafted
``modalities.toml`` is bounded before it is parsed; the folders ``mhdp bof transform`` writes are read back without
options; ``--quantile N`` is one number for every modality. None of these needs ``../shared``.
"""

import io
import json
import warnings

import numpy as np
import pytest

from mhdp._validation import check_modality_name
from mhdp.bof import FeatureEncoder, SingleRowWarning
from mhdp.cli import build_parser, main
from mhdp.data import Dataset, load_dataset
from mhdp.errors import DataError, InputError, ModelFileError
from mhdp.rawdata import read_feature_folder


def _raw(folder, v="v", q="q", n=12, seed=0):
    """A raw folder: vectors ``v`` (3-d, 6 per object, three groups) and measurements ``q`` (2 per object)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    rows = [f"o{j}," + ",".join(f"{x:.4f}" for x in rng.normal(size=3) + 3 * (j % 3)) for j in range(n) for _ in range(6)]
    (folder / f"{v}.csv").write_text("\n".join(rows) + "\n")
    (folder / f"{q}.csv").write_text("".join(f"o{j},{rng.normal() + j % 3:.3f},{rng.normal():.3f}\n" for j in range(n)))
    return folder


def _one_line_error(capsys, *needles):
    return _one_line(capsys.readouterr().err, *needles)


def _one_line(err, *needles):
    lines = [ln for ln in err.splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("mhdp: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# ---------------------------------------------------------------------------------------------- crafted encoder files


def _crafted_encoder(tmp_path, name, which=0):
    """A real encoder file (modalities v, q) whose ``which``-th modality is renamed ``name`` in the metadata and,
    for a codebook, in the arrays too: what an attacker can write."""
    raw = _raw(tmp_path / "raw")
    enc = tmp_path / "enc.npz"
    assert main(["bof", "fit", str(raw), "-o", str(enc), "--words", "v=4", "--quantile", "q=3", "-q"]) == 0
    if name is None:
        return raw, enc
    with np.load(enc, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    old = meta["modalities"][which]["name"]
    meta["modalities"][which]["name"] = name
    if meta["modalities"][which]["kind"] == "codebook":
        arrays["bof_modalities"] = np.array([name if m == old else m for m in arrays["bof_modalities"].tolist()])
    else:
        meta["quantile"] = [name if m == old else m for m in meta["quantile"]]
    arrays["meta"] = np.array(json.dumps(meta))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    enc.write_bytes(buf.getvalue())
    return raw, enc


BAD_NAMES = [
    ("../ESCAPED", "path separator"),
    ("../../ESCAPED", "path separator"),
    ("{victim}", "path separator"),          # an absolute path, filled in below
    ("sub/v", "path separator"),
    ("a\\b", "path separator"),
    ("..", "starts with '.'"),
    (".hidden", "starts with '.'"),
    ("v\x1b[31m", "U+001B"),
    ("v\nw", "U+000A"),
    ("v\u202e", "U+202E"),
    ("v\x00", "U+0000"),
    ("README", "keeps for other files"),
    ("labels", "keeps for other files"),
    ("actions", "keeps for other files"),
    ("layout", "keeps for other files"),
    (" v", "space"),
    ("x" * 201, "longer than 200 bytes"),
    ("", "is empty"),
]


@pytest.mark.parametrize("which", [0, 1], ids=["quantile-q", "codebook-v"])  # q.csv sorts before v.csv
@pytest.mark.parametrize("name, needle", BAD_NAMES, ids=[repr(n[:12]) for n, _ in BAD_NAMES])
def test_a_crafted_encoder_name_never_leaves_the_output_folder(tmp_path, capsys, name, needle, which):
    victim = tmp_path / "elsewhere" / "VICTIM"
    victim.parent.mkdir()
    (victim.parent / "VICTIM.csv").write_text("precious\n")
    name = name.replace("{victim}", str(victim))
    raw, enc = _crafted_encoder(tmp_path / "w", name, which)
    capsys.readouterr()
    out = tmp_path / "w" / "out" / "ds"
    out.parent.mkdir()
    assert main(["bof", "transform", str(enc), str(raw), "-o", str(out)]) == 2
    _one_line_error(capsys, needle, "not an mhdp feature-encoder file")
    assert (victim.parent / "VICTIM.csv").read_text() == "precious\n"
    assert not out.exists() and list(out.parent.iterdir()) == []
    assert not list(tmp_path.rglob("ESCAPED*"))
    with pytest.raises(ModelFileError, match="not an mhdp feature-encoder file"):
        FeatureEncoder.load(enc)


@pytest.mark.parametrize("edit, needle", [
    (lambda meta: meta.update(modalities=[{"name": "v", "kind": "codebook", "dim": True}]), "must list"),
    (lambda meta: meta.update(modalities="v"), "must list"),
    (lambda meta: meta.update(modalities=[]), "must list"),
    (lambda meta: meta.update(quantile=["v"]), "'quantile' does not match"),
    (lambda meta: meta.update(format_version=2), "format version"),
], ids=["bool-dim", "string", "empty", "quantile", "version"])
def test_crafted_encoder_metadata_is_one_error(tmp_path, edit, needle):
    raw, enc = _crafted_encoder(tmp_path, None)
    with np.load(enc, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    edit(meta)
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ModelFileError, match=needle):
        FeatureEncoder.load(tmp_path / "bad.npz")


@pytest.mark.parametrize("depth", [100, 5000, 200_000])
def test_deeply_nested_encoder_metadata_is_one_error(tmp_path, depth):
    raw, enc = _crafted_encoder(tmp_path, None)
    with np.load(enc, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["meta"] = np.array("[" * depth + "]" * depth)
    np.savez(tmp_path / "deep.npz", **arrays)
    with pytest.raises(ModelFileError, match="nests too deeply|wrong format name"):
        FeatureEncoder.load(tmp_path / "deep.npz")


# ---------------------------------------------------------------------------------------------- one check, every reader


@pytest.mark.parametrize("name, needle", BAD_NAMES[3:], ids=[repr(n[:12]) for n, _ in BAD_NAMES[3:]])
def test_the_shared_check(name, needle):
    with pytest.raises(InputError, match=None) as exc:
        check_modality_name(name)
    assert needle in str(exc.value)


@pytest.mark.parametrize("name", ["v", "slow_audio", "lift_slow_audio", "Sicht", "视觉", "a b", "x" * 200, "layouts",
                                  "actions-1", "README_v"])
def test_good_names_pass(name):
    assert check_modality_name(name) == name


@pytest.mark.parametrize("reader", ["dataset", "dims", "generic", "raw", "object-dir"])
@pytest.mark.parametrize("name, needle", [
    ("v\x1b[2J", "U+001B"), (" v", "space"), ("x" * 210, "longer than 200 bytes"),
    ("sub/v", "path separator"), ("labels", "keeps for other files"),
], ids=["escape", "space", "long", "slash", "labels"])
def test_every_reader_uses_the_same_check(tmp_path, reader, name, needle):
    counts = "1,2,0\n0,1,3\n"
    if reader == "dataset":
        run = lambda: Dataset((name,), {name: np.array([[1, 2], [0, 1]])}, None)  # noqa: E731
    elif reader == "dims":
        (tmp_path / "d").mkdir()
        (tmp_path / "d" / "v.csv").write_text(counts)
        run = lambda: load_dataset(tmp_path / "d", dims={name: 3})  # noqa: E731
    else:
        if "/" in name or name == "labels":
            pytest.skip("a file name cannot hold '/'; labels.csv is a side file, read as labels")
        (tmp_path / "d").mkdir()
        if reader == "generic":
            (tmp_path / "d" / f"{name}.csv").write_text(counts)
            run = lambda: load_dataset(tmp_path / "d", layout="generic")  # noqa: E731
        elif reader == "raw":
            (tmp_path / "d" / f"{name}.csv").write_text("o1,1.0,2.0\n")
            run = lambda: read_feature_folder(tmp_path / "d")  # noqa: E731
        else:
            from mhdp.data import load_objects
            (tmp_path / "d" / f"{name}.csv").write_text("1,2,0\n")
            run = lambda: load_objects([tmp_path / "d"])  # noqa: E731
    with pytest.raises((DataError, InputError)) as exc:
        run()
    assert needle in str(exc.value)


# ---------------------------------------------------------------------------------------------- modalities.toml


def _generic(folder, toml_text):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "v.csv").write_text("1,2,0\n0,1,3\n")
    (folder / "modalities.toml").write_text(toml_text)
    return folder


@pytest.mark.parametrize("toml_text, needle", [
    ("v = " + "[" * 9 + "]" * 9 + "\n", "nests arrays or tables 9 deep"),
    ("v = " + "[" * 1000 + "]" * 1000 + "\n", "nests arrays or tables 1000 deep"),
    ("v = " + "[" * 200_000 + "\n", "nests arrays or tables 200000 deep"),
    ("v = " + "{a = " * 5000 + "1" + "}" * 5000 + "\n", "nests arrays or tables 5000 deep"),
    ("[v]\nweight = " + "[" * 50 + "1" + "]" * 50 + "\n", "nests arrays or tables"),
    ("# " + "x" * (1 << 20) + "\n", "more than the 1048576"),
    ('layout = "objects"\n', "layout = 'objects'"),
    ("layout = 3\n", "layout = '3'"),
    ("[v]\nweight = [1]\n", "weight must be a positive number"),
    ("v.b.c.d.e.f.g.h.i.j.k = 1\n", "unknown setting 'b'"),
    ("[v\n", "not valid TOML"),
], ids=["9", "1000", "unclosed", "inline-tables", "in-a-table", "big", "layout-objects", "layout-int", "array-value",
        "dotted", "broken"])
def test_hostile_settings_files_are_one_line(tmp_path, capsys, toml_text, needle):
    d = _generic(tmp_path / "d", toml_text)
    with pytest.raises(DataError) as exc:
        load_dataset(d)
    assert needle in str(exc.value) and "modalities.toml" in str(exc.value)
    assert main(["fit", str(d), "-o", str(tmp_path / "m.npz"), "-q"]) == 2
    _one_line_error(capsys, needle)


@pytest.mark.parametrize("toml_text, settings", [
    ('[v]  # [[[[[[[[[[[[\nweight = 2.0\n', {"v": {"weight": 2.0}}),
    ('layout = "generic"\n[v]\nalpha0 = 1.5 # ]]]]]]]]]]]]]]]]\n', {"v": {"alpha0": 1.5}}),
    ('layout = "generic"\n["v"]\nvariables = 1\n', {"v": {"variables": 1}}),
    ("[v]\n'''\n", None),
], ids=["brackets-in-comments", "marker", "quoted-key", "broken"])
def test_brackets_in_comments_and_strings_do_not_count(tmp_path, toml_text, settings):
    d = _generic(tmp_path / "d", toml_text)
    if settings is None:
        with pytest.raises(DataError, match="not valid TOML"):
            load_dataset(d)
    else:
        assert load_dataset(d).settings == settings


# ---------------------------------------------------------------------------------------------- the folders mhdp writes


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """``mhdp bof transform`` of modalities named slow_audio (codebook) and lift_size (quantile), and a model."""
    tmp = tmp_path_factory.mktemp("written")
    raw = _raw(tmp / "raw", v="slow_audio", q="lift_size")
    (raw / "labels.csv").write_text("".join(f"o{j},{j % 3}\n" for j in range(12)))
    enc = tmp / "enc.npz"
    assert main(["bof", "fit", str(raw), "-o", str(enc), "--words", "slow_audio=4", "--quantile", "lift_size=3",
                 "-q"]) == 0
    ds = tmp / "ds"
    assert main(["bof", "transform", str(enc), str(raw), "-o", str(ds), "-q"]) == 0
    assert main(["fit", str(ds), "-o", str(tmp / "m.npz"), "--iterations", "5", "-q"]) == 0
    one = tmp / "raw1"  # one object, for plan
    one.mkdir()
    for f in ("slow_audio.csv", "lift_size.csv"):
        (one / f).write_text("".join(ln + "\n" for ln in (raw / f).read_text().splitlines() if ln.startswith("o0,")))
    assert main(["bof", "transform", str(enc), str(one), "-o", str(tmp / "one"), "-q"]) == 0
    return tmp


def test_the_written_folder_says_its_layout_and_variables(written):
    ds = load_dataset(written / "ds")
    assert ds.layout == "generic" and set(ds.modalities) == {"slow_audio", "lift_size"}
    assert ds.settings == {"lift_size": {"variables": 2}}
    assert 'layout = "generic"' in (written / "ds" / "modalities.toml").read_text()


@pytest.mark.parametrize("argv", [
    ["fit", "{ds}", "-o", "{tmp}/again.npz", "--iterations", "2", "-q"],
    ["evaluate", "{m}", "{ds}", "--observed", "slow_audio", "--methods", "random", "--samples", "50", "-q"],
    ["calibration", "{m}", "{ds}", "--observed", "slow_audio", "--samples", "50", "-q"],
    ["recognize", "{m}", "{ds}", "--samples", "50"],
    ["plan", "{m}", "{one}", "--observed", "lift_size", "--samples", "50"],
], ids=["fit", "evaluate", "calibration", "recognize", "plan"])
@pytest.mark.parametrize("layout", [[], ["--layout", "generic"]], ids=["detected", "given"])
def test_every_command_reads_the_folders_mhdp_writes(written, tmp_path, capsys, argv, layout):
    fill = {"{ds}": str(written / "ds"), "{m}": str(written / "m.npz"), "{tmp}": str(tmp_path),
            "{one}": str(written / "one")}
    args = []
    for a in argv + layout:
        for k, v in fill.items():
            a = a.replace(k, v)
        args.append(a)
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 0 and "error" not in err, err


@pytest.mark.parametrize("command", ["fit", "evaluate", "calibration", "recognize", "plan"])
def test_every_command_that_reads_a_dataset_takes_layout(command):
    pos = {"fit": ["d", "-o", "m.npz"], "evaluate": ["m", "d", "--observed", "v"],
           "calibration": ["m", "d", "--observed", "v"], "recognize": ["m", "d"], "plan": ["m", "d", "--observed", "v"]}
    for layout in ("auto", "generic", "authors", "objects"):
        assert build_parser().parse_args([command, *pos[command], "--layout", layout]).layout == layout


def test_without_the_marker_the_folder_stays_ambiguous(written, tmp_path):
    import shutil
    d = tmp_path / "copy"
    shutil.copytree(written / "ds", d)
    (d / "modalities.toml").unlink()
    with pytest.raises(DataError, match="cannot tell the layout"):
        load_dataset(d)
    assert load_dataset(d, layout="generic").modalities  # --layout still says it


# ---------------------------------------------------------------------------------------------- --quantile N


@pytest.mark.parametrize("argv, rc, needle", [
    (["--quantile", "3"], 2, "object 'o0' has 6 rows; a modality of measurements takes one row per object; "
                             "quantile=N (--quantile N) makes every modality not named in words one of measurements"),
    (["--quantile", "3", "--words", "v=4"], 0, "q: 2 measurements in 3 quantile bins"),
    (["--quantile", "3", "--words", "4"], 2, "both one number for every modality"),
    (["--quantile", "q=3", "--words", "4"], 0, "v: 4 words"),
    (["--quantile", "q=3"], 0, "v: 25 words"[:6]),
    (["--quantile", "1", "--words", "v=4"], 2, "at least 2 bins"),
    (["--quantile", "q=x"], 2, "--quantile"),
    (["--quantile", "v=3,q=3", "--words", "v=4"], 2, "both words and quantile"),
], ids=["all", "all-but-words", "both-ints", "dict", "default-words", "one-bin", "bad", "both"])
def test_quantile_takes_one_number_for_every_modality(tmp_path, capsys, argv, rc, needle):
    raw = _raw(tmp_path / "raw", n=30)
    assert main(["bof", "fit", str(raw), "-o", str(tmp_path / "e.npz"), *argv]) == rc
    err = capsys.readouterr().err
    assert needle in err, err
    if rc == 2:
        _one_line(err, needle)


@pytest.mark.parametrize("words, quantile, kinds", [
    ({"v": 4}, 3, {"v": "codebook", "q": "quantile"}),
    (None, {"q": 3}, {"v": "codebook", "q": "quantile"}),
    (5, {"q": 3}, {"v": "codebook", "q": "quantile"}),
], ids=["int-quantile", "default-words", "int-words"])
def test_feature_encoder_quantile_int(tmp_path, words, quantile, kinds):
    tables, ids, _ = read_feature_folder(_raw(tmp_path / "raw", n=30))
    enc = FeatureEncoder(words=words, quantile=quantile, random_state=0).fit(tables, ids)
    assert enc.kinds_ == kinds


@pytest.mark.parametrize("words, quantile, needle", [
    (4, 3, "both one number for every modality"),
    (None, "3", "quantile must be an int or a dict"),
    (None, 2.5, "must be a positive integer"),
], ids=["both-ints", "string", "float"])
def test_feature_encoder_refuses_bad_quantile(tmp_path, words, quantile, needle):
    tables, ids, _ = read_feature_folder(_raw(tmp_path / "raw", n=30))
    with pytest.raises(InputError, match=needle):
        FeatureEncoder(words=words, quantile=quantile).fit(tables, ids)


@pytest.mark.parametrize("words, warned", [({"v": 4, "q": 3}, ["q"]), ({"v": 4}, [])],
                         ids=["codebook-on-measurements", "quantile"])
def test_a_codebook_on_one_row_per_object_is_warned_about(tmp_path, words, warned):
    tables, ids, _ = read_feature_folder(_raw(tmp_path / "raw", n=30))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        FeatureEncoder(words=words, quantile=None if "q" in words else {"q": 3}, random_state=0).fit(tables, ids)
    got = [w for w in caught if issubclass(w.category, SingleRowWarning)]
    assert [("'q'" in str(w.message) and "--quantile q=8" in str(w.message)) for w in got] == [True] * len(warned)
