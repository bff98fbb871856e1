"""needle_mj.proctable against processes this test starts itself."""

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from needle_mj import proctable

pytestmark = pytest.mark.skipif(not proctable.available(), reason="reads the process table from /proc")


def _wait_for(cond, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)
    return cond()


def test_a_started_process_is_a_live_child_until_it_exits():
    proc = subprocess.Popen(["sleep", "30"])
    try:
        assert proc.pid in proctable.child_pids(os.getpid())
        assert proctable.is_alive(proc.pid)
        assert proctable.cmdline(proc.pid) == "sleep 30"
    finally:
        proc.kill()
    # killed but not yet reaped: a zombie, which is not alive, and still our child
    assert _wait_for(lambda: not proctable.is_alive(proc.pid))
    assert proc.pid in proctable.child_pids(os.getpid())
    proc.wait()
    assert proc.pid not in proctable.child_pids(os.getpid())
    assert not proctable.is_alive(proc.pid)
    assert proctable.cmdline(proc.pid) == ""


def test_grandchildren_are_not_children_and_odd_names_parse(tmp_path: Path):
    # the command name in /proc/PID/stat is "(name)"; a name with ") " must not shift the fields
    odd = tmp_path / "x) Z 1 (y"
    shutil.copy(shutil.which("sleep"), odd)
    shell = subprocess.Popen(["sh", "-c", f"'{odd}' 30 & echo $!; wait"], stdout=subprocess.PIPE, text=True)
    try:
        grandchild = int(shell.stdout.readline())
        assert _wait_for(lambda: proctable.child_pids(shell.pid) == [grandchild])
        assert proctable.is_alive(grandchild)
        assert grandchild not in proctable.child_pids(os.getpid())
        assert proctable.child_pids(os.getpid()).count(shell.pid) == 1
    finally:
        os.kill(grandchild, signal.SIGKILL)
        shell.wait(timeout=10)
    assert _wait_for(lambda: not proctable.is_alive(grandchild))
