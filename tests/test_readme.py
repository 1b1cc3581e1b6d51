"""Every snippet of the README runs as written.

Conventions of the README: ``python`` blocks run in order in one namespace, ``bash`` blocks line by line
in a shell, all in one scratch folder (so a later block sees the files an earlier one wrote); ``DATA`` (the
authors' data, ../shared) is set for both, and blocks that use it are skipped when it is absent. Blocks
fenced as ``sh``, ``console``, ``text`` or ``toml`` are shown, not run (installation, hour-long reproductions).
"""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT, SHARED_DATA

FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return [(lang, body) for lang, body in FENCE.findall(text) if lang in ("python", "bash")]


def test_readme_has_runnable_snippets():
    langs = [lang for lang, _ in blocks()]
    assert langs.count("python") >= 2 and langs.count("bash") >= 1


@pytest.mark.slow
def test_readme_snippets_run(tmp_path, monkeypatch):
    have_data = (SHARED_DATA / "training").is_dir()
    monkeypatch.chdir(tmp_path)
    env = dict(os.environ, DATA=str(SHARED_DATA), PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    mhdp_dir = Path(sys.executable).parent
    env["PATH"] = str(mhdp_dir) + os.pathsep + env.get("PATH", "")
    if shutil.which("mhdp", path=env["PATH"]) is None:  # pragma: no cover - the package is installed by the test command
        pytest.skip("the mhdp command is not installed")
    ns = {"__name__": "__readme__", "DATA": str(SHARED_DATA)}
    ran = 0
    for i, (lang, body) in enumerate(blocks()):
        if "DATA" in body and not have_data:
            continue
        if lang == "python":
            exec(compile(body, f"README.md python block {i}", "exec"), ns)
        else:
            r = subprocess.run(["bash", "-euo", "pipefail", "-c", body], env=env, capture_output=True, text=True, timeout=600)
            assert r.returncode == 0, f"README bash block {i} failed:\n{body}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}"
        ran += 1
    assert ran >= 3
