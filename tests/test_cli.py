"""The command line: commands, JSON output, and one-line errors with a non-zero exit."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mhdp.cli import main


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, real_data_dir):
    p = tmp_path_factory.mktemp("cli") / "exp1.npz"
    assert main(["fit", str(real_data_dir), "-o", str(p), "--iterations", "100", "--seed", "0", "--resample", "paper", "-q"]) == 0
    return p


def test_fit_info_recognize(model_file, real_data_dir, capsys):
    assert main(["info", str(model_file), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_categories"] >= 5 and len(info["training_argmax"]) == 17
    files = sorted(str(p) for p in (real_data_dir / "test").glob("object08_*.csv"))
    assert main(["recognize", str(model_file), *files, "--json", "--samples", "200"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) >= {"posterior", "argmax"}
    assert doc["argmax"] == info["training_argmax"][7]
    assert abs(sum(doc["posterior"]) - 1) < 1e-9
    assert main(["recognize", str(model_file), *files, "--modalities", "v", "--samples", "200"]) == 0
    assert "from v" in capsys.readouterr().out


def test_fit_generic_layout_with_weights(tmp_path, capsys):
    from mhdp.datasets import synthetic

    ds = synthetic(random_state=0)
    d = tmp_path / "data"
    d.mkdir()
    for m in ds.modalities[:4]:
        np.savetxt(d / f"{m}.csv", ds.counts[m], fmt="%d", delimiter=",")
    np.savetxt(d / "labels.csv", ds.labels, fmt="%d")
    out = tmp_path / "m.npz"
    assert main(["fit", str(d), "-o", str(out), "--iterations", "20", "--seed", "1", "--weights", "m1=0.5", "-q"]) == 0
    assert main(["info", str(out)]) == 0
    assert "categories over 63 training objects" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["info", "/no/such/model.npz"], "no such model file"),
        (["fit", "/no/such/dir", "-o", "x.npz"], "no such directory"),
        (["fit", ".", "-o", "x.npz", "--resample", "v=abc"], "--resample"),
    ],
)
def test_errors_are_one_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("mhdp: error:") and needle in err and "Traceback" not in err


def test_bad_object_file_exit_code(model_file, tmp_path):
    bad = tmp_path / "thing_v.csv"
    bad.write_text("1,2,-3\n")
    r = subprocess.run([sys.executable, "-m", "mhdp.cli", "recognize", str(model_file), str(bad)], capture_output=True, text=True)
    assert r.returncode == 2
    assert "negative" in r.stderr and str(bad) in r.stderr and "Traceback" not in r.stderr
    wrong = tmp_path / "thing_zz.csv"
    wrong.write_text("1,2\n")
    r = subprocess.run([sys.executable, "-m", "mhdp.cli", "recognize", str(model_file), str(wrong)], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown modality" in r.stderr and "'zz'" in r.stderr
