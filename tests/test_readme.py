"""Every code block of the README runs as written, or says why not.

Conventions of the README:

* ``python`` blocks run in order in one namespace, shell blocks (``bash``, ``sh``, ``shell``) with
  ``bash -euo pipefail``, all in one scratch folder, so a later block sees the files an earlier one wrote.
  Each python block has its own imports.
* ``DATA`` (the authors' data, ``../shared``) is set for both; blocks that use it skip, with the reason,
  when it is absent. Blocks that import ``gymnasium`` skip when the ``gym`` extra is not installed.
* A block preceded by ``<!-- not run: REASON -->`` is shown, not run (installing packages, the whole test
  suite, minutes-long reproductions, the API build). Its ``mhdp`` command lines are still parsed by the
  CLI's own parser (so every flag they name exists), and the test-suite and API-reference commands are
  checked to be the ones ``.ci/run`` runs.

Each block is one test (``test_readme_block[N-lang]``); asking for one block runs the blocks before it first.
"""

import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT, SHARED_DATA

README = ROOT / "README.md"
CI = ROOT / ".ci" / "run"
SHELLS = ("bash", "sh", "shell")
CODE = ("python",) + SHELLS
FENCE = re.compile(r"(?:^<!--\s*not run:\s*(?P<why>.*?)\s*-->\n)?^```(?P<lang>\w*)\n(?P<body>.*?)^```", re.S | re.M)
MAX_LINES = 250


def blocks():
    """(lang, body, why-not-run or None) of every fenced block of the README, in order."""
    text = README.read_text(encoding="utf-8")
    return [(m["lang"], m["body"], m["why"]) for m in FENCE.finditer(text)]


def code_blocks():
    return [(i, lang, body, why) for i, (lang, body, why) in enumerate(blocks()) if lang in CODE]


def _ids():
    return [f"{i}-{lang}" for i, lang, _, _ in code_blocks()]


def test_readme_is_short_and_every_fence_is_code():
    lines = README.read_text(encoding="utf-8").count("\n")
    assert lines <= MAX_LINES, f"README.md has {lines} lines; keep it to {MAX_LINES} (details go to docs/)"
    others = {lang for lang, _, _ in blocks()} - set(CODE)
    assert not others, f"README blocks of kinds {others} are neither run nor marked: fence them as python or bash"


def test_readme_has_runnable_snippets():
    run = [lang for _, lang, _, why in code_blocks() if why is None]
    assert run.count("python") >= 2 and sum(run.count(s) for s in SHELLS) >= 1


def _mhdp_lines(body):
    """The ``mhdp ...`` command lines of a shell block (after ``&&``, comments dropped), $DATA filled in."""
    out = []
    for line in body.splitlines():
        line = line.split(" #", 1)[0].strip()
        for part in line.split("&&"):
            words = shlex.split(part.replace('"$DATA"', "DATA").replace("$DATA", "DATA"))
            if words and words[0] == "mhdp":
                out.append(words[1:])
    return out


def test_not_run_blocks_are_checked_otherwise():
    """The blocks shown but not run: their commands parse, and the CI runs the test and API commands."""
    from mhdp.cli import build_parser

    ci = CI.read_text(encoding="utf-8")
    skipped = [(lang, body, why) for _, lang, body, why in code_blocks() if why is not None]
    assert skipped, "no block is marked <!-- not run: ... -->; drop this test if that is intended"
    for lang, body, why in skipped:
        assert why, f"a not-run block gives no reason:\n{body}"
        assert lang in SHELLS, f"only shell blocks may be shown without running (python blocks always run):\n{body}"
        for argv in _mhdp_lines(body):
            try:
                args = build_parser().parse_args(argv)
            except SystemExit as exc:  # pragma: no cover - a failure message
                pytest.fail(f"README command `mhdp {' '.join(argv)}` does not parse ({exc})")
            except Exception as exc:  # the CLI's own usage error
                pytest.fail(f"README command `mhdp {' '.join(argv)}` does not parse: {exc}")
            assert getattr(args, "func", None), f"`mhdp {' '.join(argv)}` names no command"
        for line in body.splitlines():
            cmd = line.split(" #", 1)[0].strip()
            if "-m pytest" in cmd:
                assert re.search(r"^python3? -m pytest(\s|$)", ci, re.M), ".ci/run does not run the README's test command"
            if "-m pdoc" in cmd:
                pdoc = cmd[cmd.index("-m pdoc"):]
                assert pdoc in ci, f".ci/run does not run the README's API-reference command:\n  {pdoc}"


@pytest.fixture(scope="module")
def runner(tmp_path_factory):
    return _Runner(tmp_path_factory.mktemp("readme"))


class _Runner:
    """Runs the README's blocks in order, each once, in one folder and one namespace."""

    def __init__(self, folder):
        self.folder = folder
        self.ns = {"__name__": "__readme__", "DATA": str(SHARED_DATA)}
        self.done = {}  # block index -> None (ran) or the reason it was skipped
        self.env = dict(os.environ, DATA=str(SHARED_DATA),
                        PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + self.env.get("PATH", "")

    def why_not(self, lang, body, why):
        if why is not None:
            return f"shown, not run: {why}"
        if "DATA" in body and not (SHARED_DATA / "training").is_dir():
            return f"needs the authors' data at {SHARED_DATA} (see README: where it is published)"
        if re.search(r"^import gymnasium", body, re.M) and importlib.util.find_spec("gymnasium") is None:
            return "needs the gym extra (pip install -e '.[gym]')"
        if lang in SHELLS and "mhdp " in body and shutil.which("mhdp", path=self.env["PATH"]) is None:
            return "the mhdp command is not installed (pip install -e .)"
        return None

    def run(self, index):
        for i, lang, body, why in code_blocks():
            if i > index:
                break
            if i in self.done:
                continue
            reason = self.why_not(lang, body, why)
            self.done[i] = reason
            if reason is None:
                self._run(i, lang, body)
        return self.done[index]

    def _run(self, i, lang, body):
        cwd = os.getcwd()
        os.chdir(self.folder)
        try:
            if lang == "python":
                exec(compile(body, f"README.md python block {i}", "exec"), self.ns)
            else:
                r = subprocess.run(["bash", "-euo", "pipefail", "-c", body], env=self.env, capture_output=True,
                                   text=True, timeout=600)
                assert r.returncode == 0, (f"README shell block {i} failed:\n{body}\n--- stdout\n{r.stdout}"
                                           f"\n--- stderr\n{r.stderr}")
        finally:
            os.chdir(cwd)


@pytest.mark.parametrize("index", [i for i, _, _, _ in code_blocks()], ids=_ids())
def test_readme_block(runner, index):
    reason = runner.run(index)
    if reason is not None:
        pytest.skip(reason)
