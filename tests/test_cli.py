"""The command line on synthetic data (no ../shared needed): commands, JSON output, one-line errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import write_generic
from mhdp.selection import StopRule
from mhdp.active import RecognitionSettings
from mhdp.cli import main


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory, small_data):
    d = write_generic(tmp_path_factory.mktemp("data"), small_data)
    (d / "modalities.toml").write_text("[m1]\nalpha0 = 2.0\n")
    return d


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, data_dir):
    p = tmp_path_factory.mktemp("model") / "m.npz"
    assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "60", "-q"]) == 0
    return p


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory, small_data):
    """Nine of the training objects as a test folder: what the evaluate tests check needs no more."""
    return write_generic(tmp_path_factory.mktemp("eval"), small_data.subset(range(0, 63, 7)))


@pytest.fixture(scope="module")
def object_dir(tmp_path_factory, small_data):
    d = tmp_path_factory.mktemp("obj") / "thing"
    d.mkdir()
    for m in small_data.modalities:
        np.savetxt(d / f"{m}.csv", small_data.counts[m][7:8], fmt="%d", delimiter=",")
    return d


def test_fit_info_recognize(model_file, data_dir, object_dir, capsys):
    capsys.readouterr()
    assert main(["info", str(model_file), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_categories"] >= 5 and len(info["training_argmax"]) == 63 and info["seed"] == 0
    assert main(["info", str(model_file)]) == 0
    text = capsys.readouterr().out
    assert "alpha0" in text and "N^m" in text and "m1" in text
    assert main(["recognize", str(model_file), str(object_dir), "--json", "--samples", "200"]) == 0
    docs = json.loads(capsys.readouterr().out)  # always a list, one entry per object
    assert isinstance(docs, list) and len(docs) == 1
    doc = docs[0]
    assert doc["object"] == "thing" and abs(sum(doc["posterior"]) - 1) < 1e-9
    assert main(["recognize", str(model_file), str(object_dir), "--observed", "m1", "--samples", "200"]) == 0
    assert "from m1" in capsys.readouterr().out
    assert main(["recognize", str(model_file), str(object_dir), "--modalities", "m1", "--samples", "200"]) == 2
    assert "--modalities" in capsys.readouterr().err  # no aliases: one name per option
    # a folder of several objects: each row of the generic layout
    assert main(["recognize", str(model_file), str(data_dir), "--samples", "100", "--json"]) == 0
    got = capsys.readouterr()
    assert got.out, got.err
    assert len(json.loads(got.out)) == 63


def test_recognize_and_plan_report_the_same_posterior(model_file, object_dir, capsys):
    """The same object, seed and recognition options: mhdp recognize and mhdp plan believe the same."""
    capsys.readouterr()
    for extra in ([], ["--no-calibrate", "--resamples", "2", "--seed", "3"]):
        opts = ["--observed", "m1", "--samples", "300", "--json", *extra]
        assert main(["recognize", str(model_file), str(object_dir), *opts]) == 0
        rec, = json.loads(capsys.readouterr().out)
        assert main(["plan", str(model_file), str(object_dir), *opts]) == 0
        planned = json.loads(capsys.readouterr().out)
        assert rec["posterior"] == planned["posterior"]


def test_same_seed_same_model(data_dir, tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    for p in (a, b):
        assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "5", "-q"]) == 0
    from mhdp.model import MHDP

    np.testing.assert_array_equal(MHDP.load(a).category_counts_, MHDP.load(b).category_counts_)


def test_plan_and_evaluate(model_file, eval_dir, object_dir, tmp_path, capsys):
    capsys.readouterr()
    assert main(["plan", str(model_file), str(object_dir), "--observed", "m1", "--budget", "2", "--samples", "400", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["plan"]) == 2 and set(doc["information_gain"]) == {"m2", "m3", "m4", "m5"}
    assert main(["plan", str(model_file), str(object_dir), "--observed", "m1", "--method", "random", "--budget", "3",
                 "--samples", "200", "--json"]) == 0
    json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"invalid JSON constant {c}"))
    assert main(["plan", str(model_file), str(object_dir), "--observed", "m1", "--stop-gain", "100", "--samples", "200"]) == 0
    assert "stop: stop_gain" in capsys.readouterr().out
    out = tmp_path / "ev.json"
    assert main(["evaluate", str(model_file), str(eval_dir), "--observed", "m1", "--methods", "greedy,lazy,best",
                 "--samples", "200", "--json", str(out), "-q"]) == 0
    res = json.loads(out.read_text())
    for m in ("greedy", "lazy", "best"):
        assert {"kl", "kl_per_object", "accuracy", "sequences", "ig_evaluations"} <= set(res[m])
    assert "KL@0" in capsys.readouterr().out
    assert main(["evaluate", str(model_file), str(eval_dir), "--observed", "m1", "--methods", "greedy", "--samples", "100",
                 "--costs", "m2=30,m3=30,m4=40,m5=10", "--time-budget", "60", "--adaptive-mc", "0.05", "--json", "-q"]) == 0
    res = json.loads(capsys.readouterr().out)  # --json alone: stdout, nothing else
    assert "vs_time" in res["greedy"] and "stopping" in res["greedy"]
    assert main(["plan", str(model_file), str(object_dir), "--observed", "m1", "--actions", "a=m2+m3;b=m4",
                 "--samples", "200", "--json"]) == 0
    assert set(json.loads(capsys.readouterr().out)["information_gain"]) == {"a", "b"}


def test_actions_from_modalities_toml_reach_the_planner(tmp_path, capsys):
    from mhdp.datasets import bundled_actions
    from mhdp.model import MHDP

    ds = bundled_actions(objects_per_class=4, random_state=0)
    d = tmp_path / "data"
    d.mkdir()
    for m in ds.modalities:
        np.savetxt(d / f"{m}.csv", ds.counts[m], fmt="%d", delimiter=",")
    (d / "modalities.toml").write_text('[actions]\ntap = ["coarse1", "coarse2"]\nsqueeze = ["fine", "noise1"]\nwave = ["noise2", "noise3"]\n')
    model = tmp_path / "m.npz"
    assert main(["fit", str(d), "-o", str(model), "--iterations", "30", "-q"]) == 0
    assert MHDP.load(model).actions_ == {"tap": ["coarse1", "coarse2"], "squeeze": ["fine", "noise1"], "wave": ["noise2", "noise3"]}
    obj = tmp_path / "obj"
    obj.mkdir()
    np.savetxt(obj / "start.csv", ds.counts["start"][:1], fmt="%d", delimiter=",")
    capsys.readouterr()
    assert main(["plan", str(model), str(obj), "--observed", "start", "--samples", "200", "--json"]) == 0
    assert set(json.loads(capsys.readouterr().out)["information_gain"]) == {"tap", "squeeze", "wave"}


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["info", "/no/such/model.npz"], "no such model file"),
        (["fit", "/no/such/dir", "-o", "x.npz"], "no such"),
        (["fit", ".", "-o", "x.npz", "--resample", "v=abc"], "--resample"),
        (["fit", ".", "-o", "x.npz", "--weights", "m1=1,m1=2"], "given twice"),
        (["fit", ".", "-o", "x.npz", "--representation", "bogus"], "choose from 'auto', 'dispersion', 'paper'"),
        (["fit", ".", "-o", "x.npz", "--split-merge", "x"], "--split-merge"),
        (["fit", ".", "-o", "x.npz", "--alpha0", "ml"], "--alpha0"),
        (["fit", ".", "-o", "/dev/null"], "not a regular file"),
        (["fit", ".", "-o", "/no/such/dir/x.npz"], "no such directory"),
    ],
)
def test_errors_are_one_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhdp: error:") and needle in err and "Traceback" not in err


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--observed", "zz"], "unknown modality"),
        (["--observed", ""], "name at least one"),
        (["--observed", "m1", "--costs", "zz=3"], "unknown action"),
        (["--observed", "m1", "--costs", "m2=1,m2=2"], "given twice"),
        (["--observed", "m1", "--stop-confidence", "0.5"], "use mhdp evaluate"),
        (["--observed", "m1,m2,m3,m4,m5"], "nothing to plan"),
    ],
)
def test_plan_errors(model_file, object_dir, extra, needle, capsys):
    assert main(["plan", str(model_file), str(object_dir), "--samples", "100", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhdp: error:") and needle in err


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--observed", "m1", "--methods", "magic"], "unknown method"),
        (["--observed", "m1", "--methods", ""], "name at least one"),
        (["--observed", "m1,m2,m3,m4,m5"], "nothing to choose"),
        (["--observed", ""], "name at least one"),
    ],
)
def test_evaluate_errors(model_file, data_dir, extra, needle, capsys):
    assert main(["evaluate", str(model_file), str(data_dir), "--samples", "100", "-q", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhdp: error:") and needle in err


def test_evaluate_refuses_a_bad_json_target_before_running(model_file, data_dir, tmp_path, capsys):
    assert main(["evaluate", str(model_file), str(data_dir), "--observed", "m1", "--json", str(tmp_path), "-q"]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_bad_object_file_exit_code(model_file, tmp_path):
    bad = tmp_path / "thing_m1.csv"
    bad.write_text("1,2,-3,0,0,0,0,0\n")
    r = subprocess.run([sys.executable, "-m", "mhdp.cli", "recognize", str(model_file), str(bad)], capture_output=True, text=True)
    assert r.returncode == 2
    assert "negative" in r.stderr and str(bad) in r.stderr and "Traceback" not in r.stderr
    wrong = tmp_path / "thing_zz.csv"
    wrong.write_text("1,2\n")
    r = subprocess.run([sys.executable, "-m", "mhdp.cli", "recognize", str(model_file), str(wrong)], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown modality" in r.stderr and "'zz'" in r.stderr


def test_every_argument_has_help():
    from mhdp.cli import build_parser

    def walk(p):
        for a in p._actions:
            if a.dest in ("help", "version"):
                continue
            if a.__class__.__name__ == "_SubParsersAction":
                for name, sp in a.choices.items():
                    assert sp.description, f"subcommand {name} has no description"
                    walk(sp)
            else:
                assert a.help, f"argument {a.option_strings or a.dest} of {p.prog} has no help"

    walk(build_parser())


def test_cli_on_the_authors_data(tmp_path, real_data_dir, capsys):
    model = tmp_path / "m.npz"
    assert main(["fit", str(real_data_dir), "-o", str(model), "--iterations", "80", "--seed", "2", "--resample", "paper", "-q"]) == 0
    files = sorted(str(p) for p in (real_data_dir / "test").glob("object08_*.csv"))
    capsys.readouterr()
    assert main(["plan", str(model), *files, "--observed", "v", "--budget", "2", "--samples", "400", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["plan"]) == 2 and set(doc["information_gain"]) == {"as", "ah", "h"}
    assert main(["evaluate", str(model), str(real_data_dir / "test"), "--observed", "v", "--methods", "greedy",
                 "--samples", "200", "--json", "-q"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["reference_rule"] == "twins" and len(res["objects"]) == 17


def test_cli_optimizer_names_are_the_librarys():
    from mhdp.cli import build_parser
    from mhdp.selection import OPTIMIZERS

    plan = build_parser()._subparsers._group_actions[0].choices["plan"]
    method = next(a for a in plan._actions if a.dest == "method")
    assert set(method.choices) == set(OPTIMIZERS)


def test_fit_with_chains_reports_agreement(data_dir, tmp_path, capsys):
    p = tmp_path / "c.npz"
    assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "10", "--chains", "2"]) == 0
    assert "agreement between chains" in capsys.readouterr().err
    assert main(["info", str(p), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["n_chains"] == 2 and -1 <= doc["chain_ari"] <= 1 and len(doc["chain_log_joint"]) == 2


def test_fit_an_ensemble_writes_the_models_of_fit_ensemble(data_dir, tmp_path, capsys):
    from mhdp import load_dataset
    from mhdp.ensemble import fit_ensemble
    from mhdp.model import MHDP

    p = tmp_path / "e.npz"
    assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "8", "--seed", "3", "--ensemble", "3"]) == 0
    err = capsys.readouterr().err
    files = [p, tmp_path / "e-1.npz", tmp_path / "e-2.npz"]
    assert all(f.is_file() for f in files) and not (tmp_path / "e-3.npz").exists()
    assert "an ensemble of 3 models" in err and "agreement between the models: ARI" in err
    ref = fit_ensemble(load_dataset(data_dir), 3, 3, n_iter=8)
    for f, r in zip(files, ref):
        m = MHDP.load(f)
        assert m.random_state == r.random_state
        np.testing.assert_array_equal(m.category_counts_, r.category_counts_)
    # the first is --seed's own model: the same file a plain fit writes
    assert main(["fit", str(data_dir), "-o", str(tmp_path / "one.npz"), "--iterations", "8", "--seed", "3", "-q"]) == 0
    np.testing.assert_array_equal(MHDP.load(tmp_path / "one.npz").category_counts_, MHDP.load(p).category_counts_)
    # an unwritable sibling is refused before anything is fitted or written
    (tmp_path / "x-1.npz").mkdir()
    assert main(["fit", str(data_dir), "-o", str(tmp_path / "x.npz"), "--ensemble", "2", "-q"]) == 2
    assert "is a directory" in capsys.readouterr().err and not (tmp_path / "x.npz").exists()


def test_fit_representation_and_split_merge_options_reach_the_model(data_dir, tmp_path, capsys):
    from mhdp.model import MHDP

    p = tmp_path / "m.npz"
    assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "5", "--representation", "paper", "-q"]) == 0
    m = MHDP.load(p)
    assert m.get_params()["split_merge"] == 0  # --representation paper is MHDP.paper()
    ref = MHDP.paper(n_iter=5, random_state=0).fit(__import__("mhdp").load_dataset(data_dir))
    np.testing.assert_array_equal(m.category_counts_, ref.category_counts_)
    assert main(["info", str(p), "--json", str(tmp_path / "i.json")]) == 0
    info = json.loads((tmp_path / "i.json").read_text())
    assert info["split_merge"] == 0 and info["representation"] == "paper"
    assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "5", "--representation", "dispersion",
                 "--split-merge", "3", "-q"]) == 0
    m = MHDP.load(p)
    assert m.get_params()["split_merge"] == 3 and m.get_params()["representation"] == "dispersion"
    assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "5", "-q"]) == 0
    assert MHDP.load(p).get_params()["split_merge"] == MHDP().split_merge  # the library's default
    assert main(["fit", str(data_dir), "-o", str(p), "--split-merge", "-1", "-q"]) == 2
    # the default "auto" says which balance rule it applied, in text and JSON, and keeps saying it after a reload
    assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "25", "-q"]) == 0
    capsys.readouterr()
    assert main(["info", str(p), "--json", "-"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["representation"] == "auto" and info["balance_applied"] in ("dispersion", "worth-median")
    assert info["balance_applied"] == MHDP.load(p).balance_rule_
    assert main(["info", str(p)]) == 0
    assert f"representation auto (balance {info['balance_applied']} here)" in capsys.readouterr().out


def test_fit_finds_the_variables_and_paper_leaves_them(tmp_path, capsys):
    from mhdp.data import Dataset
    from mhdp.model import MHDP

    rng = np.random.default_rng(0)
    y = np.repeat([0, 1], 5)
    q = np.zeros((10, 12), dtype=np.int64)  # 3 variables of 4 bins, one feature each
    for j in range(10):
        for v in range(3):
            q[j, 4 * v + rng.integers(4)] = 1
    h = rng.multinomial(20, np.ones(6) / 6, size=10)
    d = write_generic(tmp_path / "d", Dataset(("q", "h"), {"q": q, "h": h}, None, y))
    p = tmp_path / "m.npz"
    assert main(["fit", str(d), "-o", str(p), "--iterations", "5", "-q"]) == 0
    assert MHDP.load(p).variables_ == {"q": 3, "h": None}
    assert main(["info", str(p)]) == 0
    assert "variables" in capsys.readouterr().out
    assert main(["info", str(p), "--json", str(tmp_path / "i.json")]) == 0
    assert json.loads((tmp_path / "i.json").read_text())["variables"] == {"q": 3, "h": None}
    assert main(["fit", str(d), "-o", str(p), "--iterations", "5", "--representation", "paper", "-q"]) == 0
    assert MHDP.load(p).variables_ == {"q": None, "h": None}
    (d / "modalities.toml").write_text("[q]\nvariables = 5\n")
    assert main(["fit", str(d), "-o", str(p), "--iterations", "5", "-q"]) == 2
    assert "variables" in capsys.readouterr().err


def test_plan_and_evaluate_with_the_label_target(model_file, eval_dir, object_dir, capsys):
    assert main(["plan", str(model_file), str(object_dir), "--observed", "m1", "--samples", "200", "--target", "labels",
                 "--json"]) == 0
    lab = json.loads(capsys.readouterr().out)
    assert main(["plan", str(model_file), str(object_dir), "--observed", "m1", "--samples", "200", "--json"]) == 0
    cat = json.loads(capsys.readouterr().out)
    assert lab["target"] == "labels" and cat["target"] == "category"
    assert all(lab["information_gain"][a]["value"] < cat["information_gain"][a]["value"] for a in cat["information_gain"])
    assert main(["evaluate", str(model_file), str(eval_dir), "--observed", "m1", "--methods", "greedy", "--samples", "100",
                 "--target", "labels", "--reference", "label-posterior", "--json", "-q"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["reference_rule"] == "label-posterior" and len(res["greedy"]["accuracy"]) == 5
    assert main(["plan", str(model_file), str(object_dir), "--observed", "m1", "--target", "label"]) == 2


def test_indifference_option(model_file, eval_dir, object_dir, capsys):
    base = ["plan", str(model_file), str(object_dir), "--observed", "m1", "--samples", "200", "--json"]
    assert main(base + ["--indifference", "0.99"]) == 0  # every action within 99% of the best: the first is taken
    assert json.loads(capsys.readouterr().out)["plan"] == ["m2"]
    assert main(base + ["--indifference", "-0.1"]) == 2
    assert "indifference" in capsys.readouterr().err
    assert main(["evaluate", str(model_file), str(eval_dir), "--observed", "m1", "--methods", "greedy", "--samples",
                 "100", "--indifference", "0.99", "--json", "-q"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert all(seq[0] == "m2" for seq in res["greedy"]["sequences"])


def test_info_reports_the_labels_of_each_category(model_file, small_data, capsys):
    assert main(["info", str(model_file), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    am = np.asarray(info["training_argmax"])
    assert len(info["category_labels"]) == info["n_categories"]
    for k, counts in enumerate(info["category_labels"]):
        want = np.bincount(small_data.labels[am == k], minlength=small_data.labels.max() + 1)
        assert {int(v): c for v, c in counts.items()} == {v: int(c) for v, c in enumerate(want) if c}
        assert list(counts.values()) == sorted(counts.values(), reverse=True)
    assert set(info["label_evidence"]) == set(small_data.modalities)
    assert main(["info", str(model_file)]) == 0
    out = capsys.readouterr().out
    assert "labels " in out and "evidence for the labels' partition" in out


@pytest.fixture(scope="module")
def other_model_file(tmp_path_factory, data_dir):
    p = tmp_path_factory.mktemp("other") / "m1.npz"
    assert main(["fit", str(data_dir), "-o", str(p), "--seed", "1", "--iterations", "30", "-q"]) == 0
    return p


def test_plan_with_an_ensemble(model_file, other_model_file, data_dir, object_dir, tmp_path, capsys):
    from mhdp.active import ActivePerception
    from mhdp.decision import DECISION_MC
    from mhdp.session import plan
    from mhdp.model import MHDP

    other = other_model_file
    capsys.readouterr()
    base = ["plan", str(model_file), str(object_dir), "--observed", "m1", "--samples", "200", "--method", "greedy",
            "--ensemble", str(other)]
    assert main(base + ["--budget", "3", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    # the library's plan over the two models, from caches seeded as the command's
    models = [MHDP.load(model_file), MHDP.load(other)]
    obs = {"m1": np.loadtxt(object_dir / "m1.csv", delimiter=",", dtype=np.int64).ravel()}
    ap = ActivePerception(models, settings=RecognitionSettings(n_samples=200))
    caches = ap.caches(0)
    for c in caches:
        c.add(obs)
    res, single, rec = plan(ap, obs, StopRule(budget=3), "greedy", random_state=0, cache=caches, mc=DECISION_MC)
    assert doc["ensemble"] == 2 and len(doc["plan"]) == 3 and doc["plan"] == res.sequence
    assert doc["gains"] == [float(g) for g in res.chosen_gains]
    assert {a: v["value"] for a, v in doc["information_gain"].items()} == {a: e.value for a, e in single.items()}
    assert doc["posterior"] == rec.posterior.tolist() and len(doc["posteriors"]) == 2
    # budget 1 is the first action of the longer plan (the first step is the same computation)
    assert main(base + ["--json"]) == 0
    assert json.loads(capsys.readouterr().out)["plan"] == doc["plan"][:1]
    assert main(base + ["--budget", "2"]) == 0
    out = capsys.readouterr().out
    assert "an ensemble of 2 models" in out and "mean over the models" in out and " -> " in out
    # a time budget plans on copies of the objective: it works for an ensemble too, and is never exceeded
    assert main(base + ["--costs", "m2=3,m3=1,m4=2,m5=2", "--time-budget", "4", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["plan"] and doc["cost_spent"] <= 4


def test_ensemble_mismatch_is_a_one_line_error(model_file, data_dir, object_dir, small_data, tmp_path, capsys):
    fewer_data = write_generic(tmp_path / "fewer", small_data, modalities=["m1", "m2", "m3"])
    fewer = tmp_path / "fewer.npz"
    assert main(["fit", str(fewer_data), "-o", str(fewer), "--iterations", "5", "-q"]) == 0
    capsys.readouterr()
    for argv in (["plan", str(model_file), str(object_dir), "--observed", "m1"],
                 ["evaluate", str(model_file), str(data_dir), "--observed", "m1", "-q"]):
        assert main(argv + ["--samples", "100", "--ensemble", str(fewer)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("mhdp: error: --ensemble: model 1 of the ensemble has modalities") and "Traceback" not in err
        assert str(fewer) in err and err.count("\n") == 1
        assert main(argv + ["--samples", "100", "--ensemble", str(tmp_path / "missing.npz")]) == 2
        assert "Traceback" not in capsys.readouterr().err
    assert main(["plan", str(model_file), str(object_dir), "--observed", "m1", "--ensemble", f"{fewer},{fewer}"]) == 2
    assert "given twice" in capsys.readouterr().err


def test_evaluate_with_an_ensemble(model_file, other_model_file, small_data, tmp_path, capsys):
    from mhdp.model import MHDP
    from mhdp.protocol import evaluate

    test = small_data.subset([2, 9, 40])
    test_dir = write_generic(tmp_path / "test", test)
    capsys.readouterr()
    argv = ["evaluate", str(model_file), str(test_dir), "--observed", "m1", "--methods", "greedy,lazy,best",
            "--samples", "100", "--seed", "3", "-q", "--ensemble", str(other_model_file)]
    assert main(argv + ["--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    models = [MHDP.load(model_file), MHDP.load(other_model_file)]
    want = evaluate(models, test, ["m1"], ["greedy", "lazy", "best"], settings=RecognitionSettings(n_samples=100), random_state=3).to_json()
    assert doc["n_models"] == 2
    for key in ("greedy", "lazy", "best", "object_seeds", "full_posterior"):
        assert doc[key] == want[key]
    assert main(argv) == 0
    assert "an ensemble of 2 models" in capsys.readouterr().out


def test_calibration_command(model_file, eval_dir, tmp_path, capsys):
    assert main(["calibration", str(model_file), str(eval_dir), "--observed", "m1", "--samples", "200", "-q"]) == 0
    out = capsys.readouterr().out
    assert "realised" in out and "ratio" in out and "m2" in out
    j = tmp_path / "c.json"
    assert main(["calibration", str(model_file), str(eval_dir), "--observed", "m1", "--samples", "200", "-q",
                 "--json", str(j)]) == 0
    doc = json.loads(j.read_text())
    assert doc["initial"] == ["m1"] and set(doc["actions"]) >= {"m2"} and doc["actions"]["m2"]["n"] > 0
    assert main(["calibration", str(model_file), str(eval_dir), "--observed", "zz", "-q"]) == 2
    assert "unknown initial modality" in capsys.readouterr().err
