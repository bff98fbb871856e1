"""Running `needle-mj` as a user does: a subprocess, its exit code and its one error line."""

import subprocess
import sys


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "needle_mj.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def assert_refused(res, fragment):
    assert res.returncode != 0
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error:") and fragment in lines[0], lines[0]
