"""The README and the documentation site: every python block runs as written and checks what it
shows (each ends its work with assertions about the motion or the numbers it produced), and the
site builds with every cross-reference resolved."""

import importlib.util
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def _python_blocks(text):
    """The bodies of the fenced ```python blocks of a markdown text."""
    blocks, current = [], None
    for line in text.splitlines():
        if current is None and line.strip() == "```python":
            current = []
        elif current is not None and line.strip() == "```":
            blocks.append("\n".join(current) + "\n")
            current = None
        elif current is not None:
            current.append(line)
    return blocks


BLOCKS = {}
for page in PAGES:
    for i, code in enumerate(_python_blocks(page.read_text())):
        BLOCKS.setdefault(code, f"{page.relative_to(ROOT)}:{i}")  # a block repeated runs once
CASES = [(name, code) for code, name in BLOCKS.items()]


def test_readme_and_guides_have_python_examples():
    assert len(_python_blocks((ROOT / "README.md").read_text())) >= 1
    assert len(CASES) >= 10


@pytest.mark.parametrize("name, code", CASES, ids=[name for name, _ in CASES])
def test_example_runs_and_checks_its_result(name, code, tmp_path, monkeypatch):
    assert any(line.lstrip().startswith("assert ") for line in code.splitlines()), \
        f"{name}: an example must assert what it shows"
    monkeypatch.chdir(tmp_path)  # files an example writes land in a temporary directory
    exec(compile(code, name, "exec"), {"__name__": "__example__"})


def test_docs_site_builds_strictly(tmp_path):
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings") is None:
        pytest.skip("the docs extra is not installed (pip install -e '.[docs]')")
    out = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert out.returncode == 0, out.stdout + out.stderr
    assert (tmp_path / "site" / "api" / "simulate" / "index.html").exists()
    # Every page of the API reference documents the objects it names.
    assert "jaxparticles.simulate" in (tmp_path / "site" / "api" / "simulate" / "index.html").read_text()
