"""The README's Python examples use the front door only (``import tailorme``), and run."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

import tailorme

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_examples_need_only_import_tailorme():
    blocks = python_blocks()
    assert blocks, "README.md has no Python example"
    for code in blocks:
        tree = ast.parse(code)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                assert not (node.module or "").startswith("tailorme"), ast.unparse(node)
            if isinstance(node, ast.Import):
                for a in node.names:
                    assert not a.name.startswith("tailorme."), ast.unparse(node)
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id == "tailorme"):
                assert node.attr in tailorme.__all__, f"tailorme.{node.attr} is not exported"


@pytest.mark.slow
@pytest.mark.parametrize("k", range(len(python_blocks())))
def test_readme_example_runs(k):
    res = subprocess.run([sys.executable, "-c", python_blocks()[k]], capture_output=True,
                         text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
