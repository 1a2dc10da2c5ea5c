"""Every python block of the README runs as written, and checks what it shows: each block ends
its work with assertions about the motion or the numbers it produced."""

import pathlib
import re

import pytest

README = pathlib.Path(__file__).parent.parent / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_python_examples():
    assert len(BLOCKS) >= 5


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_block_runs_and_checks_its_result(code):
    assert re.search(r"^\s*assert ", code, flags=re.M), "a README example must assert what it shows"
    exec(compile(code, str(README), "exec"), {})
