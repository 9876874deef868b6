"""Every ```python block of docs/*.md runs as written (each in a fresh namespace, in a
folder holding the bundled data as ``gemini.csv`` and ``campaign.csv``), except those
marked ``<!-- not run: why -->`` on the line before: fragments, cluster scripts, and
examples another test runs. The README's blocks: tests/test_readme.py."""

from __future__ import annotations

import pathlib
import re
import shutil
import warnings

import pytest

from freeflight.data import bundled

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"
BLOCK = re.compile(r"^(<!-- not run: [^\n]*-->\n)?```python\n(.*?)^```", flags=re.MULTILINE | re.DOTALL)
BLOCKS = [(f"{path.name}:{i}", code) for path in sorted(DOCS.glob("*.md"))
          for i, (skip, code) in enumerate(BLOCK.findall(path.read_text())) if not skip]


def test_every_block_is_run_or_says_why_not():
    marked = sum(len(re.findall(r"<!-- not run: ", p.read_text())) for p in DOCS.glob("*.md"))
    total = sum(len(re.findall(r"^```python$", p.read_text(), flags=re.MULTILINE)) for p in DOCS.glob("*.md"))
    assert len(BLOCKS) + marked == total and BLOCKS


@pytest.mark.parametrize("code", [code for _, code in BLOCKS], ids=[name for name, _ in BLOCKS])
def test_docs_example_runs(code, tmp_path, monkeypatch):
    for name in ("gemini.csv", "campaign.csv"):
        shutil.copy(bundled("gemini.csv"), tmp_path / name)
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        exec(compile(code, "<docs example>", "exec"), {"__name__": "__docs__"})
