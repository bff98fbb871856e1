"""Safe output: atomic files, locked output directories, and atomic directory publishing
that only ever replaces what needle-mj itself wrote.

- `atomic_path` / `write_json_atomic`: write a temporary sibling, then rename it onto the name.
- `output_lock(out)`: an exclusive, non-waiting lock on an output directory for a whole run.
  The lock file sits beside the directory (`.NAME.needle-mj.lock` in its parent), so it is
  never part of the output and survives the directory being swapped; the holder's pid is
  written into it, and it is removed on release (a kill -9 leaves an unlocked, harmless
  one). A second writer fails at once with one line naming that pid.
- `publish_dir(tmp, out, writer)`: move a finished temporary directory onto `out`. The new
  directory records the names it holds in `.needle-mj-owned.json` (the ownership record).
  An existing `out` is replaced only if everything in it is owned (listed there, or, for
  directories written before the record existed, recognised by `writer.legacy`); otherwise
  it is refused and nothing is touched. The old directory is moved aside and only its owned
  files are deleted, so `out` is always either the old complete output or the new one.
- `prepare_publish(out, writer)`: the same check, before long work, plus the clean-up of
  what a killed run of needle-mj left beside `out` (its own `.NAME.needle-mj-*.tmp`
  directories, and a `.old` one that a kill between the two renames left instead of `out`).

- `check_output_path(out, ours=...)`: the one rule every command's output path goes
  through, before any work: a UTF-8 path, not a symbolic link, writable, not inside another
  needle-mj output, and, where something is already there, recognised by `ours` as this
  command's own (the publisher's ownership record for a `Writer`); otherwise it is refused
  and left untouched.
- `owned_file(dir, name, writer)`: add or replace one file in an output directory that
  records its files (demo's recordings), under the same rule.

Every failure is an `OutputError` (a ValueError: the CLI prints it as one line, exit 2)
naming the path. An OSError while writing names the final file, never a temporary one.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

OWNERSHIP_FILE = ".needle-mj-owned.json"
OWNERSHIP_SCHEMA = "needle-mj/owned/1"
LOCK_SUFFIX = ".needle-mj.lock"


class OutputError(ValueError):
    """An output path that cannot be written, is refused or is locked; the message is one
    line naming the path."""


def os_error_line(err: OSError, what: str = "cannot write") -> str:
    """One line for an OSError: what failed, the path(s) and the reason."""
    where = err.filename if err.filename is not None else ""
    if err.filename2 is not None:
        where = f"{where} -> {err.filename2}"
    reason = err.strerror or str(err) or type(err).__name__
    return f"{what} {where}: {reason}" if where else f"{what}: {reason}"


def renamed_os_error(err: OSError, temporaries: dict[Path, Path], default: str | Path | None = None) -> OSError:
    """`err` naming the final path instead of a temporary one (a file in, or the whole of,
    one of `temporaries`: temporary -> final), or naming `default` where it names nothing (an
    error of write(2), such as a full disk, carries no file name)."""

    def final(name):
        if name is None:
            return None
        p = Path(os.fsdecode(name))
        for tmp, real in temporaries.items():
            if p == tmp:
                return str(real)
            if p.is_relative_to(tmp):
                return str(Path(real) / p.relative_to(tmp))
        return os.fsdecode(name)

    name, name2 = final(err.filename), final(err.filename2)
    if name is None and default is not None:
        name = str(default)
    if (name, name2) == (err.filename, err.filename2):
        return err
    return OSError(err.errno, err.strerror or str(err) or type(err).__name__, name, None, name2)


# ------------------------------------------------------------------------------ atomic files
@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed onto `path`, on any
    error it is removed and `path` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes owner-only files; give the result the permissions of a normal file
        if tmp_path.is_file():
            os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    except OSError as err:
        tmp_path.unlink(missing_ok=True)
        raise renamed_os_error(err, {tmp_path: path}, path) from None
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: str | Path, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# ------------------------------------------------------------------------------ checks
Ours = Callable[[Path], "str | None"]
"""A command's recogniser of its own output: given the existing output (a non-empty
directory, or a file), None if this command wrote it (it may replace or resume it), else
why not, as the rest of the sentence "--out PATH ..." ("holds no dataset manifest")."""


def path_text(p: str | Path) -> str:
    """`p` for a message, also when it is not valid UTF-8 (its bad bytes as \\xNN)."""
    return os.fsencode(p).decode("utf-8", "backslashreplace")


def check_output_path(out: str | Path, what: str = "--out", *, kind: str = "dir",
                      ours: "Writer | Ours | None" = None) -> Path:
    """The rule for every command's output path (README "Reliability"), checked before any
    work; raises OutputError (one line, naming the path) and touches nothing:

    - the path is UTF-8 text (it goes into manifests and messages);
    - it is not a symbolic link, dangling or not, nor is a missing part of it one: a
      command never writes through a link (it would replace the link, or write where the
      link points);
    - it is absent, or a directory (kind "dir") or a regular file (kind "file");
    - the nearest existing directory above it is writable, and is not an output another
      needle-mj command recorded as its own (`OWNERSHIP_FILE`);
    - what is already there (a non-empty directory, or a file) is this command's own: a
      `Writer`'s ownership record (or legacy recogniser) lists every entry, or `ours(out)`
      returns None. Without `ours` only an absent path or an empty directory is accepted.
    """
    out = Path(out)
    _check_path(out, what, kind)
    if isinstance(ours, Writer):
        _check_owned_dir(out, ours, what)
        return out
    if kind == "dir":
        present = out.is_dir() and any(out.iterdir())
    else:
        present = out.is_file()
    if present:
        if ours is None:
            reason = "exists and is not empty" if kind == "dir" else "exists"
        else:
            reason = ours(out)
        if reason is not None:
            raise OutputError(f"{what} {out} {reason}; refusing to touch it: choose another {_option(what)}")
    return out


def _option(what: str) -> str:
    """The option to change: `what` itself, or --out for a file named after it (a sidecar)."""
    return what if what.startswith("--") else "--out"


def _check_path(out: Path, what: str, kind: str) -> None:
    """`check_output_path` without the ownership of `out` itself (for the lock, which is
    taken on outputs that are already ours)."""
    try:
        os.fsencode(out).decode("utf-8")
    except UnicodeDecodeError:
        raise OutputError(f"{what} {path_text(out)} is not valid UTF-8; give a UTF-8 path") from None
    if out.is_symlink():
        kind_ = "a dangling symbolic link" if not out.exists() else "a symbolic link"
        real = "a real directory path" if kind == "dir" else "a path that is not a link"
        raise OutputError(f"{what} {out} is {kind_}; needle-mj never writes through one: give {real}")
    if kind == "dir" and out.exists() and not out.is_dir():
        raise OutputError(f"{what} {out} exists and is not a directory")
    if kind == "file" and out.exists() and not out.is_file():
        what_is = "a directory" if out.is_dir() else "not a regular file"
        raise OutputError(f"{what} {out} exists and is {what_is}; give a file name")
    # the nearest existing directory above: temporaries, the lock and new directories go there
    probe = out.parent
    while not probe.exists():
        if probe.is_symlink():
            raise OutputError(f"{what} {out}: {probe} is a dangling symbolic link")
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise OutputError(f"cannot write to {what} {out}: {probe} is a file")
    for d in (probe, out) if out.is_dir() else (probe,):  # a resumed directory is written in place
        if not os.access(d, os.W_OK | os.X_OK):
            reason = "read-only file system" if _read_only_fs(d) else "permission denied"
            raise OutputError(f"cannot write to {what} {out}: {d} is not writable ({reason})")
    inside = probe
    rec = inside / OWNERSHIP_FILE
    if rec.is_file():
        try:
            by = json.loads(rec.read_text()).get("writer")
        except (OSError, ValueError, AttributeError):
            by = None
        by = f"needle-mj {by}" if isinstance(by, str) and is_simple_name(by) else "needle-mj"
        raise OutputError(f"{what} {out} lies inside {inside}, an output of {by}: "
                          "needle-mj never adds to another command's output; choose another place")


def _check_owned_dir(out: Path, writer: "Writer", what: str) -> None:
    """Refuse a non-empty `out` unless `writer`'s record (or legacy recogniser) owns all of it."""
    if not (out.is_dir() and any(out.iterdir())):
        return
    if owned_names(out, writer) is None:
        raise OutputError(f"{what} {out} exists and is not {writer.what}; refusing to touch it: choose another {_option(what)}")
    foreign = foreign_entries(out, writer)
    if foreign:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise OutputError(
            f"{what} {out} holds files that needle-mj {writer.name} did not write ({shown}); "
            f"refusing to touch it: choose another {_option(what)}"
        )


def _read_only_fs(p: Path) -> bool:
    try:
        return bool(os.statvfs(p).f_flag & os.ST_RDONLY)
    except OSError:
        return False


# ------------------------------------------------------------------------------ locking
def lock_file_for(out: str | Path) -> Path:
    """Where `output_lock(out)` keeps its lock: beside the directory, in its parent."""
    out = Path(out)
    return out.parent / f".{out.name}{LOCK_SUFFIX}"


_HELD: dict[tuple[str, int], int] = {}
_HELD_GUARD = threading.Lock()


@contextlib.contextmanager
def output_lock(out: str | Path) -> Iterator[None]:
    """Hold an exclusive lock on the output directory `out` for the block. It does not
    wait: if another process (or thread) holds it, raise OutputError naming its pid. The
    same thread may nest it (reproduce's stages lock their own subdirectories; a train
    command and its writer lock the same one). The OS drops the lock when the process
    dies, so a killed run never leaves a stale lock."""
    import filelock

    out = Path(out)
    _check_path(out, "--out", "dir")
    key = (os.path.abspath(out), threading.get_ident())
    with _HELD_GUARD:
        if key in _HELD:
            _HELD[key] += 1
            nested = True
        else:
            nested = False
    if nested:
        try:
            yield
        finally:
            with _HELD_GUARD:
                _HELD[key] -= 1
        return
    path = lock_file_for(out)
    if path.is_symlink():  # the pid would be written through it, and the link removed on release
        raise OutputError(f"cannot lock --out {out}: {path} is a symbolic link; remove it")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(os_error_line(err, "cannot create the output directory's parent")) from None

    def write_pid(fd: int) -> None:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)

    lock = filelock.FileLock(str(path), timeout=0, on_acquired=write_pid)
    try:
        lock.acquire()
    except filelock.Timeout:
        raise OutputError(f"{out} is being written by another needle-mj process (pid {_holder_pid(path)})") from None
    except OSError as err:
        raise OutputError(os_error_line(err, f"cannot lock --out {out}: cannot create")) from None
    with _HELD_GUARD:
        _HELD[key] = 1
    try:
        yield
    finally:
        with _HELD_GUARD:
            _HELD.pop(key, None)
        # unlinked while still held, so a clean run leaves nothing beside --out; a process
        # that opened this inode before the unlink sees it unlinked after flock and does
        # not count it as acquired (filelock's own check), so two holders are impossible
        with contextlib.suppress(OSError):
            path.unlink()
        lock.release()


def _holder_pid(path: Path) -> str:
    try:
        text = path.read_text().strip()
    except OSError:
        return "unknown"
    return text if text.isdigit() else "unknown"


# ------------------------------------------------------------------------------ ownership
_SIMPLE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")


def is_simple_name(name: object) -> bool:
    """A plain file name: no separator, not '.', '..', absolute or hidden."""
    return isinstance(name, str) and bool(_SIMPLE_NAME.fullmatch(name)) and name not in (".", "..")


@dataclass(frozen=True)
class Writer:
    """What one needle-mj command writes into a published directory.

    name: recorded in the ownership file ("evaluate", "train").
    what: what its output is called in messages ("a model directory").
    may_write(name): the file names this writer can ever write; a recorded name outside
        them is not trusted (treated as foreign), so a doctored record cannot make us
        delete anything else.
    legacy(dir): for a directory written before ownership records existed, the names in it
        that this writer wrote (recognised from its own outputs), or None if it is not one.
    """

    name: str
    what: str
    may_write: Callable[[str], bool]
    legacy: Callable[[Path], set[str] | None] | None = None


def owned_names(d: Path, writer: Writer) -> set[str] | None:
    """The names in `d` that needle-mj wrote as `writer` (without the record itself), or
    None if `d` carries no usable record of ours."""
    rec = d / OWNERSHIP_FILE
    if rec.is_file() and not rec.is_symlink():
        try:
            obj = json.loads(rec.read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(obj, dict) or obj.get("schema_version") != OWNERSHIP_SCHEMA or obj.get("writer") != writer.name:
            return None
        files = obj.get("files")
        if not isinstance(files, list):
            return None
        return {f for f in files if is_simple_name(f) and writer.may_write(f)}
    if writer.legacy is not None:
        names = writer.legacy(d)
        return None if names is None else {f for f in names if is_simple_name(f) and writer.may_write(f)}
    return None


def foreign_entries(d: Path, writer: Writer) -> list[str]:
    """Entries of directory `d` that needle-mj did not write as `writer` (everything, if
    `d` has no record of ours). Owned names must be regular files, not links."""
    owned = owned_names(d, writer)
    out = []
    for p in sorted(d.iterdir()):
        mine = owned is not None and (p.name == OWNERSHIP_FILE or p.name in owned or _temp_of(p.name, writer))
        if mine and p.is_file() and not p.is_symlink():
            continue
        out.append(p.name)
    return out


def remove_owned(d: Path, writer: Writer) -> list[str]:
    """Delete the files of `d` that needle-mj wrote as `writer`, then `d` if it is empty.
    Returns what was left (foreign entries, never touched)."""
    if d.is_symlink() or not d.is_dir():
        return [d.name]
    owned = owned_names(d, writer)
    temps = [p.name for p in d.iterdir() if _temp_of(p.name, writer)] if owned is not None else []
    for name in sorted(owned or ()) + temps:
        p = d / name
        if p.is_file() and not p.is_symlink():
            p.unlink()
    rec = d / OWNERSHIP_FILE
    if owned is not None and rec.is_file() and not rec.is_symlink():
        rec.unlink()
    left = sorted(p.name for p in d.iterdir())
    if not left:
        d.rmdir()
    return left


# ------------------------------------------------------------------------------ publishing
def _sibling(out: Path, kind: str) -> Path:
    return out.parent / f".{out.name}.needle-mj-{secrets.token_hex(4)}.{kind}"


def _own_siblings(out: Path, kind: str) -> list[Path]:
    """needle-mj's own temporary siblings of `out` (by their naming pattern), oldest first."""
    pat = re.compile(rf"\.{re.escape(out.name)}\.needle-mj-[0-9a-f]{{8}}\.{kind}")
    if not out.parent.is_dir():
        return []
    found = [p for p in out.parent.iterdir() if pat.fullmatch(p.name) and p.is_dir() and not p.is_symlink()]
    return sorted(found, key=lambda p: p.stat().st_mtime_ns)


def new_publish_tmp(out: Path) -> Path:
    """A fresh private temporary directory beside `out`, named by needle-mj's pattern so
    that a later run can recognise (and remove) it if this one is killed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(out, "tmp")
    tmp.mkdir(mode=0o700)
    return tmp


def prepare_publish(out: str | Path, writer: Writer, *, clean: bool = True) -> None:
    """Before long work: refuse an `out` that cannot be published to, i.e. that holds
    anything needle-mj did not write as `writer`. With `clean` (only under
    `output_lock(out)`): restore an `out` that a kill between the two renames of
    `publish_dir` left moved aside, and delete the temporary directories of killed runs."""
    out = Path(out)
    _check_path(out, "--out", "dir")
    if clean:
        if not out.exists():
            olds = [p for p in _own_siblings(out, "old") if owned_names(p, writer) is not None]
            if olds:
                os.rename(olds[-1], out)  # the previous complete output, back in place
        for tmp in _own_siblings(out, "tmp"):
            shutil.rmtree(tmp, ignore_errors=True)  # made by needle-mj, wholly its own
        for old in _own_siblings(out, "old"):
            with contextlib.suppress(OSError):
                remove_owned(old, writer)
    check_output_path(out, ours=writer)


def publish_dir(tmp: Path, out: Path, writer: Writer) -> None:
    """Move the finished directory `tmp` (regular files only) onto `out` atomically, with
    an ownership record of what it holds. The caller holds `output_lock(out)`. Refuses
    (OutputError, nothing touched) an `out` holding anything not owned."""
    names = sorted(p.name for p in tmp.iterdir() if p.name != OWNERSHIP_FILE)
    for n in names:
        p = tmp / n
        if not is_simple_name(n) or not writer.may_write(n) or p.is_symlink() or not p.is_file():
            raise OutputError(f"internal: {writer.name} wrote an unexpected entry {p}")
    write_json_atomic(tmp / OWNERSHIP_FILE, {"schema_version": OWNERSHIP_SCHEMA, "writer": writer.name, "files": names})
    mask = _umask()
    for n in [*names, OWNERSHIP_FILE]:
        os.chmod(tmp / n, 0o666 & ~mask)
    os.chmod(tmp, 0o777 & ~mask)  # our temporaries are private until published
    prepare_publish(out, writer, clean=False)
    if not out.exists():
        os.rename(tmp, out)
        return
    if not any(out.iterdir()):
        os.replace(tmp, out)  # rename(2) replaces an empty directory atomically
        return
    old = _sibling(out, "old")
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    with contextlib.suppress(OSError):
        remove_owned(old, writer)  # only ever our own files; anything else stays in `old`


@contextlib.contextmanager
def publishing(out: str | Path, writer: Writer) -> Iterator[Path]:
    """Lock `out`, check it, and yield a temporary directory to fill; on success publish
    it onto `out`, on any error or interrupt remove it and leave `out` as it was."""
    out = Path(out)
    with output_lock(out):
        prepare_publish(out, writer)
        tmp = new_publish_tmp(out)
        try:
            yield tmp
            publish_dir(tmp, out, writer)
        except OSError as err:
            shutil.rmtree(tmp, ignore_errors=True)
            raise renamed_os_error(err, {tmp: out}, out) from None  # name the file as it will be
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


_TEMP_FILE = re.compile(r"\.(.+)\.[a-z0-9_]{8}\.tmp")  # atomic_path's (tempfile.mkstemp's) names


def _temp_of(name: str, writer: Writer) -> bool:
    """True for atomic_path's temporary of a name `writer` writes (also of a temporary of one)."""
    base = name
    while (m := _TEMP_FILE.fullmatch(base)) is not None:
        base = m.group(1)
    return base != name and is_simple_name(base) and writer.may_write(base)


@contextlib.contextmanager
def owned_file(out: str | Path, name: str, writer: Writer) -> Iterator[Path]:
    """Add or replace the one file `name` in the output directory `out` (made if absent),
    keeping the other files `writer` wrote there: lock `out`, check it (`check_output_path`
    with `writer`), and yield a temporary path to fill; on success it is renamed onto
    out/name. The name goes into the ownership record first, so a failure in between leaves
    at most a recorded name that is not there, never an unrecorded file."""
    out = Path(out)
    if not is_simple_name(name) or not writer.may_write(name):
        raise OutputError(f"internal: {writer.name} cannot write {name!r}")
    with output_lock(out):
        if out.is_dir() and not out.is_symlink() and owned_names(out, writer) is not None:
            for p in out.iterdir():  # a killed run's temporaries (atomic_path's names), ours to drop
                if _temp_of(p.name, writer) and p.is_file() and not p.is_symlink():
                    p.unlink()
        check_output_path(out, ours=writer)
        out.mkdir(parents=True, exist_ok=True)
        names = sorted((owned_names(out, writer) or set()) | {name})
        write_json_atomic(out / OWNERSHIP_FILE, {"schema_version": OWNERSHIP_SCHEMA, "writer": writer.name, "files": names})
        with atomic_path(out / name) as tmp:
            yield tmp


__all__ = [
    "LOCK_SUFFIX", "OWNERSHIP_FILE", "OutputError", "Writer", "atomic_path", "check_output_path", "foreign_entries",
    "is_simple_name", "lock_file_for", "new_publish_tmp", "os_error_line", "output_lock", "owned_file", "owned_names",
    "path_text", "prepare_publish", "publish_dir", "publishing", "remove_owned", "renamed_os_error",
    "write_bytes_atomic", "write_json_atomic",
]
