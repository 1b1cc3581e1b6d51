"""Issue 9 on the command line and the writers: every refusal is one line, exit 2, before any long work; outputs safe.

One test per class of defect, parametrised over its instances; no ../shared needed.
"""

import json
import os
import stat
import threading

import numpy as np
import pytest

from conftest import write_generic
from mhdp.cli import main


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory, small_data):
    return write_generic(tmp_path_factory.mktemp("hdata"), small_data, small_data.modalities[:3], labels=False)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, data_dir):
    p = tmp_path_factory.mktemp("hmodel") / "m.npz"
    assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "20", "-q"]) == 0
    return p


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory, small_data):
    """Nine objects of ``data_dir`` as a test folder (enough for what evaluate is checked for here)."""
    return write_generic(tmp_path_factory.mktemp("heval"), small_data.subset(range(0, 63, 7)), small_data.modalities[:3],
                         labels=False)


@pytest.fixture(scope="module")
def one_object(tmp_path_factory, small_data):
    d = tmp_path_factory.mktemp("hobj") / "obj"
    d.mkdir()
    np.savetxt(d / "m1.csv", small_data.counts["m1"][3:4], fmt="%d", delimiter=",")
    return d


def refused(capsys, argv, needle):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.startswith("mhdp: error:")]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------ output targets
@pytest.mark.parametrize("kind", ["device", "fifo", "symlink", "directory", "missing_parent"])
def test_output_targets_that_are_not_regular_files_are_refused_before_fitting(kind, data_dir, tmp_path, capsys):
    if kind == "device":
        target = "/dev/null"
    elif kind == "fifo":
        target = tmp_path / "fifo"
        os.mkfifo(target)
    elif kind == "symlink":
        (tmp_path / "real.npz").write_bytes(b"keep me")
        target = tmp_path / "link.npz"
        target.symlink_to(tmp_path / "real.npz")
    elif kind == "directory":
        target = tmp_path
    else:
        target = tmp_path / "no" / "such" / "m.npz"
    needle = {"device": "not a regular file", "fifo": "not a regular file", "symlink": "symbolic link",
              "directory": "is a directory", "missing_parent": "no such directory"}[kind]
    refused(capsys, ["fit", str(data_dir), "-o", str(target), "--iterations", "100000", "-q"], needle)
    if kind == "symlink":
        assert (tmp_path / "real.npz").read_bytes() == b"keep me"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_destination_is_refused_before_fitting(data_dir, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        refused(capsys, ["fit", str(data_dir), "-o", str(ro / "m.npz"), "--iterations", "100000", "-q"], "not writable")
    finally:
        ro.chmod(0o700)


@pytest.mark.parametrize("command", ["evaluate", "info", "recognize", "plan"])
def test_json_targets_are_checked_first_and_dash_is_stdout(command, model_file, eval_dir, one_object, tmp_path, capsys):
    args = {"evaluate": ["evaluate", str(model_file), str(eval_dir), "--observed", "m1", "--methods", "greedy", "-q"],
            "info": ["info", str(model_file)],
            "recognize": ["recognize", str(model_file), str(one_object)],
            "plan": ["plan", str(model_file), str(one_object), "--observed", "m1"]}[command] + ["--samples", "100"] * (command != "info")
    refused(capsys, args + ["--json", str(tmp_path)], "is a directory")
    assert main(args + ["--json", "-"]) == 0
    json.loads(capsys.readouterr().out)  # stdout holds the JSON and nothing else
    assert not (tmp_path / "-").exists()


def test_files_keep_the_umask_and_the_mode_of_the_file_they_replace(data_dir, tmp_path):
    old = os.umask(0o022)
    try:
        p = tmp_path / "m.npz"
        assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "2", "-q"]) == 0
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
        p.chmod(0o640)
        assert main(["fit", str(data_dir), "-o", str(p), "--iterations", "2", "-q"]) == 0
        assert stat.S_IMODE(p.stat().st_mode) == 0o640
    finally:
        os.umask(old)
    assert [q.name for q in tmp_path.iterdir()] == ["m.npz"]  # no temporary file left


def test_concurrent_figures_into_one_folder(tmp_path):
    from mhdp import plots

    errors = []

    def draw(i):
        try:
            plots.kl_curves({"greedy": [1.0, 0.5, 0.0], "random": [1.0, 0.8, 0.0]}, tmp_path / "same.png", title=str(i))
        except Exception as exc:  # pragma: no cover - the failure being tested
            errors.append(exc)

    threads = [threading.Thread(target=draw, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert (tmp_path / "same.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [q.name for q in tmp_path.iterdir()] == ["same.png"]


@pytest.mark.parametrize("command", [["demo", "--quick"], ["reproduce", "exp2"], ["reproduce", "bundled"]])
def test_out_naming_a_file_is_refused(command, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    refused(capsys, [*command, "-o", str(f), "-q"], "not a directory")


# ------------------------------------------------------------ option values
@pytest.mark.parametrize("option, value", [
    ("--weights", "m1=1,m1=2"), ("--resample", "m1=10,m1=20"), ("--alpha0", "m1=1,m1=2"),
])
def test_repeated_keys_in_fit_options(option, value, data_dir, tmp_path, capsys):
    refused(capsys, ["fit", str(data_dir), "-o", str(tmp_path / "m.npz"), option, value, "-q"], "given twice")


@pytest.mark.parametrize("option, value", [("--costs", "m2=1,m2=2,m3=1"), ("--actions", "a=m2;a=m3")])
def test_repeated_keys_in_plan_options(option, value, model_file, one_object, capsys):
    refused(capsys, ["plan", str(model_file), str(one_object), "--observed", "m1", option, value, "--samples", "100"], "given twice")


@pytest.mark.parametrize("option, value, needle", [
    ("--gamma", "1e308", "at most"), ("--lam", "1e308", "at most"), ("--lam", "nan", "finite"), ("--gamma", "-1", "positive"),
    ("--weights", "m1=1e308", "at most"), ("--weights", "m1=nan", "positive"), ("--alpha0", "1e300", "at most"),
    ("--resample", "m1=0", "resample"), ("--iterations", "0", ">= 1"),
])
def test_numbers_are_bounded(option, value, needle, data_dir, tmp_path, capsys):
    code = main(["fit", str(data_dir), "-o", str(tmp_path / "m.npz"), option, value, "-q"])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and "Traceback" not in err, err
    assert not (tmp_path / "m.npz").exists()


def test_samples_are_capped(model_file, one_object, capsys):
    refused(capsys, ["plan", str(model_file), str(one_object), "--observed", "m1", "--samples", str(10**9)], "n_samples")


# ------------------------------------------------------------ strict JSON
@pytest.mark.parametrize("extra", [["--method", "lazy", "--budget", "2"], ["--method", "random", "--budget", "2"],
                                   ["--observed", "m1,m2", "--method", "lazy"]])
def test_plan_json_is_strict(extra, model_file, tmp_path, small_data, capsys):
    obj = tmp_path / "o"
    obj.mkdir()
    for m in ("m1", "m2"):
        np.savetxt(obj / f"{m}.csv", small_data.counts[m][3:4], fmt="%d", delimiter=",")
    observed = [] if "--observed" in extra else ["--observed", "m1"]
    assert main(["plan", str(model_file), str(obj), *observed, *extra, "--samples", "100", "--json"]) == 0
    json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"invalid JSON constant {c}"))


# ------------------------------------------------------------ escapes in what is printed
def test_escape_sequences_are_never_printed_raw(model_file, tmp_path, small_data, capsys):
    evil = tmp_path / "\x1b[31mred"
    evil.mkdir()
    np.savetxt(evil / "m1.csv", small_data.counts["m1"][3:4], fmt="%d", delimiter=",")
    code = main(["recognize", str(model_file), str(evil), "--samples", "100"])
    out = capsys.readouterr()
    assert "\x1b" not in out.out and "\x1b" not in out.err
    assert code in (0, 2)
