"""The Linux process table, read from /proc: which processes a process started, and whether
a process still runs. Used where a check must see processes from the outside (the worker
pools' workers outliving a killed driver: benchmarks/soak_generate.py and the generate tests).
Linux only: `available()` says whether /proc can be read.
"""

from __future__ import annotations

from pathlib import Path

_PROC = Path("/proc")


def available() -> bool:
    """Whether this system has a readable /proc process table."""
    return (_PROC / "self" / "stat").exists()


def stat_fields(pid: int) -> list[str] | None:
    """/proc/PID/stat after the command name, split: [state, ppid, ...]; None if gone. The name
    is in parentheses and may itself hold spaces or ')', so split after the last ')'."""
    try:
        return (_PROC / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def child_pids(pid: int) -> list[int]:
    """The processes whose parent is `pid` (direct children only), in /proc order."""
    kids = []
    for d in _PROC.iterdir():
        if d.name.isdigit():
            fields = stat_fields(int(d.name))
            if fields is not None and int(fields[1]) == pid:
                kids.append(int(d.name))
    return kids


def pool_worker_pids(pid: int) -> list[int]:
    """The worker processes of the pools `pid` runs (needle_mj.workers): the children of its
    multiprocessing fork server, and any children it spawned directly (`spawn_main`). The fork
    server itself, which lives as long as `pid`, is not one."""
    found = []
    for k in child_pids(pid):
        line = cmdline(k)
        if "spawn_main" in line:
            found.append(k)
        elif "multiprocessing.forkserver" in line:
            found.extend(child_pids(k))
    return found


def parent_pid(pid: int) -> int | None:
    """The parent of `pid` (None if it is gone)."""
    fields = stat_fields(pid)
    return None if fields is None else int(fields[1])


def is_alive(pid: int) -> bool:
    """Whether `pid` exists and is not a zombie (exited, not yet reaped)."""
    fields = stat_fields(pid)
    return fields is not None and fields[0] != "Z"


def cmdline(pid: int) -> str:
    """The process's command line, arguments joined by spaces ("" if gone or unreadable)."""
    try:
        return (_PROC / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


__all__ = ["available", "child_pids", "cmdline", "is_alive", "parent_pid", "pool_worker_pids", "stat_fields"]
