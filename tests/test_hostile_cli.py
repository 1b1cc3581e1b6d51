"""The command line as a hostile tester and a new user see it: one name per flag, the same flags on every
command, plain numbers in messages, labels that are all -1, the order of objects, progress away from a
terminal, reproduce's summary and mhdp report. Every case is a row of a table; none needs ../shared."""

import argparse
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from conftest import write_generic
from mhdp import cli
from mhdp.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


def _commands():
    """Every (sub)command's parser, by its name as typed: 'fit', 'bof fit', 'reproduce exp2', ..."""
    out = {}

    def walk(p, prefix):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    full = f"{prefix} {name}".strip()
                    subs = [x for x in sp._actions if isinstance(x, argparse._SubParsersAction)]
                    if subs:
                        walk(sp, full)
                    else:
                        out[full] = sp

    walk(build_parser(), "")
    return out


COMMANDS = _commands()


def _flags(cmd):
    return {s for a in COMMANDS[cmd]._actions for s in a.option_strings}


WRITES_FILES = ["fit", "bof fit", "bof transform", "demo", "reproduce exp1", "reproduce exp2", "reproduce bundled", "report"]
JSON = ["fit", "info", "recognize", "plan", "evaluate", "calibration", "demo", "reproduce exp1", "reproduce exp2",
        "reproduce bundled"]
SEED = ["fit", "recognize", "plan", "evaluate", "calibration", "report", "demo", "reproduce exp1", "reproduce exp2",
        "reproduce bundled", "bof fit"]
WORKERS = ["evaluate", "calibration", "reproduce exp1", "reproduce exp2", "reproduce bundled"]
QUIET = ["fit", "recognize", "plan", "evaluate", "calibration", "report", "demo", "reproduce exp1", "reproduce exp2",
         "reproduce bundled", "bof fit", "bof transform"]


@pytest.mark.parametrize("cmd, flag, present", [
    *[(c, "-o", True) for c in WRITES_FILES],
    *[(c, "--output", True) for c in WRITES_FILES],
    *[(c, "--out", False) for c in COMMANDS],
    *[(c, "--json", True) for c in JSON],
    *[(c, "--seed", True) for c in SEED],
    ("info", "--seed", False),  # nothing random in describing a model file: not offered, not claimed
    *[(c, "-q", True) for c in QUIET],
    *[(c, flag, True) for c in WORKERS for flag in ("--workers", "--ray", "--threads")],
    *[(c, "--workers", False) for c in COMMANDS if c not in WORKERS],
])
def test_the_same_flag_on_every_command(cmd, flag, present):
    assert (flag in _flags(cmd)) == present, f"mhdp {cmd}: {flag} {'missing' if present else 'offered'}"


def _readme_list(flag):
    text = " ".join((ROOT / "README.md").read_text().split())
    m = re.search(r"((?:`[a-z ]+`, )*`[a-z ]+`,? and `[a-z ]+`) take `" + re.escape(flag), text)
    assert m, f"the README names no list of commands taking {flag}"
    return {c.split()[0] if c.startswith("reproduce") else c for c in re.findall(r"`([a-z ]+)`", m.group(1))}


@pytest.mark.parametrize("flag", ["--json", "--seed", "--workers"])
def test_the_readme_list_of_commands_is_true_and_complete(flag):
    have = {c.split()[0] if c.startswith("reproduce") else c for c in COMMANDS if flag in _flags(c)}
    assert _readme_list(flag) == have


@pytest.mark.parametrize("argv, message", [
    (["fit", "d", "-o", "m.npz", "--iterations", "-5"], "'-5': must be an integer >= 1"),
    (["fit", "d", "-o", "m.npz", "--iterations", "0"], "'0': must be an integer >= 1"),
    (["fit", "d", "-o", "m.npz", "--iterations", "x"], "'x' is not an integer"),
    (["fit", "d", "-o", "m.npz", "--split-merge", "-1"], "'-1': must be an integer >= 0"),
    (["fit", "d", "-o", "m.npz", "--seed", "-3"], "'-3': must be an integer >= 0"),
    (["recognize", "m.npz", "o", "--samples", "0"], "'0': must be an integer >= 1"),
    (["recognize", "m.npz", "o", "--samples", "-2"], "'-2': must be an integer >= 1"),
    (["evaluate", "m.npz", "t", "--observed", "m1", "--seeds", "0"], "'0': must be an integer >= 1"),
    (["reproduce", "exp2", "-o", "x", "--iterations", "-1"], "'-1': must be an integer >= 1"),
    (["demo", "--out", "x"], "unrecognized arguments: --out"),
    (["reproduce", "exp2", "--out", "x"], "required: -o/--output"),  # --out is not a name of it
    (["fit", "d", "-o", "m.npz", "--iter", "5"], "unrecognized arguments: --iter"),  # no abbreviations either
    (["report", "m.npz"], "required: -o/--output"),
])
def test_one_message_per_bad_flag(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mhdp: error: ") and message in err, err


@pytest.mark.parametrize("check, args, shown", [
    ("check_real", (np.float64(1.5), 0, 1), "got 1.5"),
    ("check_real", (np.float32(-2.5), 0), "got -2.5"),
    ("check_real", (np.float64("nan"),), "got nan"),
    ("check_positive", (np.float64(-1.5),), "got -1.5"),
    ("check_positive", (np.int64(-3),), "got -3"),
    ("check_positive", (np.float64(7.25), 5), "got 7.25"),
    ("check_int", (np.float64(1.5),), "got 1.5"),
    ("check_int", (np.int64(-4), 0), "got -4"),
    ("check_positive", (1e9, 1e6), "at most 1e+06, got 1000000000"),
    ("check_real", (np.float64(3.0), 0, 2), "got 3"),
])
def test_numbers_are_shown_plainly(check, args, shown):
    from mhdp import _validation
    from mhdp.errors import InputError

    with pytest.raises(InputError) as exc:
        getattr(_validation, check)("x", *args)
    assert shown in str(exc.value) and "np." not in str(exc.value) and "numpy" not in str(exc.value)


# ---------------------------------------------------------------- data on disk


@pytest.fixture(scope="module")
def folders(tmp_path_factory, small_data):
    base = tmp_path_factory.mktemp("hostile")
    plain = write_generic(base / "plain", small_data)
    none = write_generic(base / "none", small_data, labels=False)
    np.savetxt(none / "labels.csv", -np.ones(small_data.n_objects, dtype=int), fmt="%d")  # "-1: no label", every one
    # the test sets: eight of the training objects (with their ids), labelled and all -1
    rows = list(range(0, 63, 8))
    part = small_data.subset(rows)
    test = write_generic(base / "test", part)
    test_none = write_generic(base / "test_none", part, labels=False)
    np.savetxt(test_none / "labels.csv", -np.ones(part.n_objects, dtype=int), fmt="%d")
    for d in (test, test_none):
        (d / "objects.txt").write_text("".join(f"{small_data.object_ids[j]}\n" for j in rows))
    few = base / "few"
    few.mkdir()
    rows = [40, 3, 21]
    for m in small_data.modalities:
        np.savetxt(few / f"{m}.csv", small_data.counts[m][rows], fmt="%d", delimiter=",")
    (few / "objects.txt").write_text("zeta\nalpha\nmid\n")
    for name, j in (("bee", 9), ("ant", 12)):  # loose files <name>_<modality>.csv
        for m in small_data.modalities[:2]:
            np.savetxt(base / f"{name}_{m}.csv", small_data.counts[m][j:j + 1], fmt="%d", delimiter=",")
    models = {}
    for name, d in (("plain", plain), ("none", none)):
        models[name] = base / f"{name}.npz"  # fitted on all 63 objects
        assert main(["fit", str(d), "-o", str(models[name]), "--iterations", "40", "-q"]) == 0
    return {"base": base, "plain": test, "none": test_none, "train": plain, "few": few, "models": models}


@pytest.mark.parametrize("order, expected", [
    (["few"], ["zeta", "alpha", "mid"]),  # objects.txt's order, never sorted
    (["bee", "few", "ant"], ["bee", "zeta", "alpha", "mid", "ant"]),  # the arguments' order
    (["ant", "bee"], ["ant", "bee"]),
    (["bee"], ["bee"]),  # one object: a list of one
])
def test_recognize_json_is_a_list_in_the_order_given(folders, order, expected, small_data, capsys):
    base, mods = folders["base"], small_data.modalities[:2]
    paths = []
    for o in order:
        paths += [str(folders["few"])] if o == "few" else [str(base / f"{o}_{m}.csv") for m in mods]
    capsys.readouterr()
    assert main(["recognize", str(folders["models"]["plain"]), *paths, "--samples", "100", "--json", "-q"]) == 0
    docs = json.loads(capsys.readouterr().out)
    assert isinstance(docs, list) and [d["object"] for d in docs] == expected
    for d in docs:  # the model has training labels: P(label | observed) beside the category
        assert abs(sum(d["label_posterior"]) - 1) < 1e-9 and d["label"] in d["labels"]


@pytest.mark.parametrize("model, labelled", [("plain", True), ("none", False)])
def test_recognize_text_has_the_label_posterior_when_there_are_labels(folders, model, labelled, capsys):
    capsys.readouterr()
    assert main(["recognize", str(folders["models"][model]), str(folders["few"]), "--samples", "100"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and all(("; labels " in line) == labelled for line in out)


@pytest.mark.parametrize("argv, check", [
    (["info", "{none_model}", "--json"], lambda doc: "ari" not in doc and "category_labels" not in doc),
    (["evaluate", "{none_model}", "{none}", "--observed", "m1", "--methods", "random", "--samples", "100", "--json", "-q"],
     lambda doc: doc["reference_rule"] == "twins"),
    (["calibration", "{none_model}", "{none}", "--observed", "m1", "--samples", "100", "--json", "-q"],
     lambda doc: doc["accuracy_before"] is None and doc["accuracy_rule"] is None),
    # the model has labels, the test data's are all -1: no labels on that side either
    (["evaluate", "{plain_model}", "{none}", "--observed", "m1", "--methods", "random", "--samples", "100", "--json", "-q"],
     lambda doc: doc["reference_rule"] == "twins"),
])
def test_labels_that_are_all_minus_one_are_no_labels(folders, argv, check, capsys):
    fill = {"none_model": folders["models"]["none"], "plain_model": folders["models"]["plain"], "none": folders["none"]}
    capsys.readouterr()
    assert main([a.format(**fill) for a in argv]) == 0
    assert check(json.loads(capsys.readouterr().out))


@pytest.mark.parametrize("argv, message", [
    (["evaluate", "{none_model}", "{none}", "--observed", "m1", "--reference", "labels", "-q"],
     "the model's training data has none (no labels.csv, or every label -1)"),
    (["evaluate", "{plain_model}", "{none}", "--observed", "m1", "--reference", "label-posterior", "-q"],
     "the test data has none (no labels.csv, or every label -1)"),
    (["plan", "{plain_model}", "{few}", "--observed", "m1"], "plan takes one object; the files hold 3: zeta, alpha, mid"),
    (["report", "{plain_model}", "{plain}", "-o", "{plain}"], "exists and is not an empty folder"),
    (["report", "{plain_model}", "{plain}", "-o", "{base}/r1", "--object", "nobody", "--samples", "50", "-q"],
     "--object: no test object 'nobody'"),
    (["report", "{plain_model}", "{plain}", "-o", "{base}/r2", "--observed", "zz", "-q"], "unknown modality 'zz'"),
    (["report", "{plain_model}", "-o", "{base}/no/such/dir"], "no such directory"),
])
def test_refusals(folders, argv, message, capsys):
    fill = {"none_model": folders["models"]["none"], "plain_model": folders["models"]["plain"], "none": folders["none"],
            "plain": folders["plain"], "few": folders["few"], "base": folders["base"]}
    capsys.readouterr()
    assert main([a.format(**fill) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (folders["base"] / "r1").exists() and not (folders["base"] / "r2").exists()
    assert not [p for p in folders["base"].iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("command, rule", [
    (["evaluate", "--methods", "random"], "acc@: the top category is the category holding most training objects"),
    (["evaluate", "--methods", "random", "--reference", "label-posterior"], "acc@: the most probable label"),
    (["calibration"], "label accuracy: the most probable label"),
])
def test_the_accuracy_rule_is_named(folders, command, rule, capsys):
    capsys.readouterr()
    argv = [command[0], str(folders["models"]["plain"]), str(folders["plain"]), "--observed", "m1", "--samples", "100",
            "-q", *command[1:]]
    assert main(argv) == 0
    assert rule in capsys.readouterr().out


def test_evaluate_and_calibration_agree_on_the_same_rule(folders, capsys):
    """label-posterior in evaluate is the rule of calibration: the accuracy before any action is the same."""
    base = [str(folders["models"]["plain"]), str(folders["plain"]), "--observed", "m1", "--samples", "400", "-q", "--json"]
    capsys.readouterr()
    assert main(["evaluate", *base, "--methods", "random", "--reference", "label-posterior"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert main(["calibration", *base]) == 0
    cal = json.loads(capsys.readouterr().out)
    assert cal["accuracy_rule"] == ev["reference_rule"] == "label-posterior"
    assert abs(ev["random"]["accuracy"][0] - cal["accuracy_before"]) <= 0.13  # at most one object of eight


ALL_FIGURES = {"categories_labels.png", "information_gain.png", "calibration.png", "curves.png"}


@pytest.mark.parametrize("test, figures, scored", [
    ("plain", ALL_FIGURES, True),            # test objects with labels: accuracy beside the KL
    ("few", ALL_FIGURES, False),             # no labels, ids no training object has: the KL only
    (None, {"categories_labels.png"}, False),  # the model alone
])
def test_report_writes_linked_pngs(folders, test, figures, scored, tmp_path, capsys):
    out = tmp_path / "rep"
    argv = ["report", str(folders["models"]["plain"]), *([str(folders[test])] if test else []), "-o", str(out),
            "--samples", "50", "-q"]
    assert main(argv) == 0
    assert {p.name for p in out.iterdir()} == figures | {"report.md"}
    page = (out / "report.md").read_text()
    for f in figures:
        assert (out / f).read_bytes()[:8] == PNG and (out / f).stat().st_size > 2000
        assert f"]({f})" in page
    assert ("acc@0" in page) == scored
    assert "['" not in page and "{'" not in page and "np." not in page  # no Python lists or dicts in the cells
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_report_without_labels_has_no_confusion_and_same_seed_same_page(folders, tmp_path):
    pages = []
    for name in ("a", "b"):
        assert main(["report", str(folders["models"]["none"]), str(folders["none"]), "-o", str(tmp_path / name),
                     "--samples", "50", "-q"]) == 0
        pages.append((tmp_path / name / "report.md").read_text())
    assert pages[0] == pages[1] and "no labels" in pages[0]
    assert not (tmp_path / "a" / "categories_labels.png").exists()


@pytest.mark.parametrize("updates, interval, lines", [
    (5, 0.0, 6),     # a line at every update, then a last one
    (5, 3600.0, 0),  # quick work: no line at all
    (0, 0.0, 0),
])
def test_progress_away_from_a_terminal_is_log_lines(updates, interval, lines, monkeypatch):
    from mhdp import _progress

    monkeypatch.setattr(_progress, "INTERVAL", interval)
    err = io.StringIO()
    monkeypatch.setattr("sys.stderr", err)
    bar = _progress.tqdm(total=5, desc="evaluate", unit="object", disable=None)
    assert isinstance(bar, _progress.LogLines)
    for _ in range(updates):
        bar.update(1)
    bar.close()
    got = err.getvalue().splitlines()
    assert len(got) == lines and all(g.startswith("mhdp: evaluate: ") for g in got)
    if lines:
        assert got[-1].startswith("mhdp: evaluate: 5/5 objects") and got[-1].rstrip().endswith("done")


@pytest.mark.parametrize("disable, logs", [(True, False), (None, True), (False, True)])
def test_progress_kind(disable, logs, monkeypatch):
    from mhdp import _progress

    monkeypatch.setattr("sys.stderr", io.StringIO())
    bar = _progress.tqdm(total=3, desc="x", disable=disable)
    assert isinstance(bar, _progress.LogLines) == logs and (logs or bar.disable)
    bar.close()


def test_evaluate_logs_progress_when_not_a_terminal(folders, monkeypatch, capsys):
    from mhdp import _progress

    monkeypatch.setattr(_progress, "INTERVAL", 0.0)
    capsys.readouterr()
    assert main(["evaluate", str(folders["models"]["plain"]), str(folders["plain"]), "--observed", "m1", "--methods",
                 "random", "--samples", "50"]) == 0
    err = capsys.readouterr().err
    assert "mhdp: evaluate: " in err and "objects" in err


@pytest.mark.parametrize("experiment, res, needles", [
    ("exp2", {"experiment": "exp2", "n_categories_per_seed": [14], "ari_pure": {"mean": 0.9},
              "ig_evaluations": {"lazy": {"mean": 80.0}, "greedy": {"mean": 190.0}}, "figures": {"kl": "kl.png"}},
     ["categories formed: 14 (paper 14)", "lazy greedy 80.0", "results.json", "report.md", "kl.png"]),
    ("bundled", {"experiment": "bundled", "kl_curves": {"joint": [1, 0.5], "sum": [1, 0.6], "max": [1, 0.7]},
                 "report": "# a long report\n" * 50}, ["joint / sum / max: 0.500 / 0.600 / 0.700", "results.json"]),
])
def test_reproduce_prints_a_summary_and_the_paths(experiment, res, needles, monkeypatch, tmp_path, capsys):
    from mhdp import experiments

    monkeypatch.setattr(experiments, experiment, lambda *a, **kw: res)
    capsys.readouterr()
    assert main(["reproduce", experiment, "-o", str(tmp_path), "-q"]) == 0
    out = capsys.readouterr().out
    assert len(out.splitlines()) <= 3 and "# " not in out and "[" not in out
    for n in needles:
        assert n in out
    assert main(["reproduce", experiment, "-o", str(tmp_path), "-q", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == res


def test_fit_json_describes_each_model_written(folders, tmp_path, capsys):
    capsys.readouterr()
    out = tmp_path / "m.npz"
    assert main(["fit", str(folders["train"]), "-o", str(out), "--iterations", "5", "--ensemble", "2", "-q", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [m["file"] for m in doc["models"]] == [str(out), str(tmp_path / "m-1.npz")]
    assert all(m["n_categories"] >= 1 and m["n_iter"] == 5 for m in doc["models"])


@pytest.mark.parametrize("text, shown", [
    ({"v": 100, "as": 80}, "v = 100, as = 80"),
    ([14, 13], "14, 13"),
    (0.09449999999999999, "0.0945"),
    ("paper", "paper"),
])
def test_report_cells_are_plain(text, shown):
    from mhdp.experiments import _items

    assert _items(text) == shown


def test_every_new_option_has_help():
    for cmd, p in COMMANDS.items():
        for a in p._actions:
            if a.option_strings and a.help is None:
                pytest.fail(f"mhdp {cmd} {a.option_strings[0]} has no help")


def test_cli_reads_no_abbreviation():
    assert isinstance(build_parser(), cli._Parser) and not build_parser().allow_abbrev


@pytest.mark.parametrize("figure, error", [("confusion", OSError), ("kl_curves", RuntimeError), ("ig_bars", KeyboardInterrupt)])
def test_report_is_written_whole_or_not_at_all(folders, figure, error, monkeypatch, tmp_path):
    from mhdp import plots

    def broken(*a, **kw):
        raise error("disk full")

    monkeypatch.setattr(plots, figure, broken)
    out = tmp_path / "rep"
    argv = ["report", str(folders["models"]["plain"]), str(folders["few"]), "-o", str(out), "--samples", "50", "-q"]
    if error is OSError:
        assert main(argv) == 2  # one line, as every refusal
    elif error is KeyboardInterrupt:
        assert main(argv) == 130
    else:
        with pytest.raises(error):
            main(argv)
    assert list(tmp_path.iterdir()) == []  # no folder, no temporary left


@pytest.mark.parametrize("command", ["fit", "recognize", "plan", "evaluate", "calibration", "report"])
def test_every_command_that_reads_a_dataset_takes_layout(command):
    assert "--layout" in _flags(command), command
