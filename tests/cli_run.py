"""Running the CLI as a user runs it (a subprocess of the entry point), shared by the tests."""

import os
import subprocess
import sys

CLI = [sys.executable, "-m", "tailorme.app.cli"]


def run(*args, env=None, cwd=None, timeout=300):
    """``tailorme ARGS`` -> the CompletedProcess (text stdout / stderr)."""
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, env=e,
                          cwd=cwd, timeout=timeout)


def one_line_error(res, *words):
    """Exit code 2 with one ``tailorme: error:`` line holding every one of ``words``."""
    assert res.returncode == 2, (res.returncode, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tailorme: error:"), res.stderr
    for w in words:
        assert w in lines[0], lines[0]
    assert "Traceback" not in res.stderr
