"""The ``python`` and ``bash`` blocks of the pages in ``docs/`` run as written, and their links resolve.

Per page, blocks run in order, python blocks in one namespace, bash blocks with ``bash -euo pipefail``, all in
one scratch folder (the README's conventions, ``tests/test_readme.py``). Blocks fenced otherwise (``sh``,
``toml``, or without a language: the benchmark commands of ``docs/benchmarks.md``, which take minutes) are
shown, not run.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT

DOCS = ROOT / "docs"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
LINK = re.compile(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)")
PAGES = sorted(DOCS.glob("*.md"))


def _runnable(page):
    return [(lang, body) for lang, body in FENCE.findall(page.read_text(encoding="utf-8")) if lang in ("python", "bash")]


@pytest.mark.parametrize("page", [p for p in PAGES if _runnable(p)], ids=lambda p: p.name)
def test_docs_page_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    ns = {"__name__": "__docs__"}
    for i, (lang, body) in enumerate(_runnable(page)):
        if lang == "python":
            exec(compile(body, f"{page.name} python block {i}", "exec"), ns)
        else:
            r = subprocess.run(["bash", "-euo", "pipefail", "-c", body], env=env, capture_output=True, text=True,
                               timeout=600)
            assert r.returncode == 0, f"{page.name} bash block {i} failed:\n{body}\n--- stderr\n{r.stderr}"


def _anchors(page):
    """GitHub's heading anchors of a page: lower case, punctuation dropped, spaces to hyphens."""
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    heads = re.findall(r"^#+ (.*)$", text, re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in heads}


@pytest.mark.parametrize("page", PAGES + [ROOT / "README.md", ROOT / "bench" / "README.md"], ids=lambda p: p.name)
def test_relative_links_resolve(page):
    text = FENCE.sub("", page.read_text(encoding="utf-8"))
    bad = []
    for target, anchor in LINK.findall(text):
        if "://" in target or target.startswith("mailto:"):
            continue
        path = page if not target else page.parent / target
        if not path.exists():
            bad.append(target)
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            bad.append(f"{target}#{anchor}")
    assert not bad, f"{page.relative_to(ROOT)} links to missing files or headings: {bad}"
