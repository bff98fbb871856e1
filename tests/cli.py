"""Running `needle-mj` as a user does, and the same command inside the test's own process.

`run` starts the real interpreter (`python -m needle_mj.cli`): keep it where the process
boundary is what a test proves (the installed entry point, signals and kills, a lock held by
another process, resource limits, what a fresh interpreter imports).

`invoke` runs the same `needle_mj.cli.app.main()` in this process and returns the same
`CompletedProcess` (exit code, stdout, stderr as text), so the assertions read alike. It saves
each call the interpreter's start-up and the imports (about 1 s for the CLI, 2.4 s more for
torch, per call; benchmarks/RESULTS.md, 2026-12-22 session 2), which the worker pays once. What
differs from `run`, and why it does not weaken a test:
- an exception that `main()` does not turn into a line escapes in a subprocess as a traceback
  and exit 1; `invoke` prints the same traceback to its stderr and returns 1, so "one line,
  no traceback" assertions fail on it exactly as they would;
- warnings: a fresh interpreter shows each warning once with Python's default filters; pytest
  records or escalates them. `invoke` resets the filters to the interpreter's defaults for the
  call (which also clears the once-per-location registry), so a warning line appears in stderr
  as it does from `run`;
- the working directory, `sys.argv` and `warnings.showwarning` (which `main()` replaces) are
  restored afterwards, so one call leaves nothing for the next test.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import traceback
import warnings


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "needle_mj.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def invoke(*args, cwd=None) -> subprocess.CompletedProcess:
    from needle_mj.cli.app import main

    argv = ["needle-mj", *map(str, args)]
    out, err = io.StringIO(), io.StringIO()
    saved_argv, saved_cwd = sys.argv, os.getcwd()
    code: int = 0
    with warnings.catch_warnings():
        warnings.resetwarnings()  # CPython's own defaults (what `python -m needle_mj.cli` starts with)
        for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
            warnings.simplefilter("ignore", category)
        try:
            sys.argv = argv
            if cwd is not None:
                os.chdir(cwd)
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    main()
                except SystemExit as exit_:
                    # sys.exit's own rules: None is 0, an int is the status, anything else is
                    # printed and is 1
                    if exit_.code is None or isinstance(exit_.code, int):
                        code = exit_.code or 0
                    else:
                        print(exit_.code, file=sys.stderr)
                        code = 1
                except Exception:  # what the interpreter would print before exiting with 1
                    traceback.print_exc()
                    code = 1
        finally:
            sys.argv = saved_argv
            os.chdir(saved_cwd)
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def assert_refused(res, fragment):
    assert res.returncode != 0
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error:") and fragment in lines[0], lines[0]
