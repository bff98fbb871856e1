"""needle_mj.io: atomic publishing that only replaces what needle-mj wrote, output locks
that fail fast naming the holder, and the checks of an output path before any work."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

from needle_mj.io import (
    OWNERSHIP_FILE,
    OutputError,
    Writer,
    check_output_path,
    lock_file_for,
    new_publish_tmp,
    output_lock,
    prepare_publish,
    publish_dir,
    publishing,
)

from .helpers import lock_held_by_another_process

WRITER = Writer("demo-writer", "a demo output", may_write=lambda n: n.endswith(".txt"))


def snapshot(d):
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def publish(out, files: dict[str, str]) -> None:
    with publishing(out, WRITER) as tmp:
        for name, text in files.items():
            (tmp / name).write_text(text)


def hidden(d):
    return sorted(p.name for p in d.iterdir() if p.name.startswith("."))


# ------------------------------------------------------------------------------ publishing
def test_publish_records_what_it_wrote_and_replaces_only_that(tmp_path):
    out = tmp_path / "out"
    publish(out, {"a.txt": "1", "b.txt": "2"})
    assert json.loads((out / OWNERSHIP_FILE).read_text())["files"] == ["a.txt", "b.txt"]
    publish(out, {"a.txt": "new"})  # b.txt was ours: it goes with the old output
    assert snapshot(out) == {OWNERSHIP_FILE: (out / OWNERSHIP_FILE).read_bytes(), "a.txt": b"new"}
    assert not hidden(tmp_path)  # no temporary, no old copy, no lock file left


def test_publish_refuses_a_directory_holding_anything_it_did_not_write(tmp_path):
    out = tmp_path / "out"
    publish(out, {"a.txt": "1"})
    (out / "user-notes.txt").write_text("precious")  # a name we could write, but did not
    before = snapshot(out)
    with pytest.raises(OutputError, match=r"did not write \(user-notes.txt\)"):
        publish(out, {"a.txt": "2"})
    assert snapshot(out) == before and not hidden(tmp_path)
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "x.txt").write_text("mine")
    with pytest.raises(OutputError, match="exists and is not a demo output"):
        publish(plain, {"a.txt": "2"})
    assert snapshot(plain) == {"x.txt": b"mine"}


def test_a_doctored_ownership_record_cannot_make_it_delete_anything_else(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    out = tmp_path / "out"
    publish(out, {"a.txt": "1"})
    (out / "b.txt").write_text("user's")
    # the record now claims names outside the directory and a name this writer never writes
    (out / OWNERSHIP_FILE).write_text(json.dumps(
        {"schema_version": "needle-mj/owned/1", "writer": WRITER.name, "files": ["a.txt", str(victim), "../victim.txt", "b.png"]}))
    with pytest.raises(OutputError, match="did not write"):
        publish(out, {"a.txt": "2"})  # b.txt is not listed: refused
    (out / "b.txt").unlink()
    publish(out, {"a.txt": "2"})
    assert victim.read_text() == "keep" and (out / "a.txt").read_text() == "2"


def test_a_directory_from_before_ownership_records_is_recognised_by_its_writer(tmp_path):
    legacy_writer = Writer("demo-writer", "a demo output", may_write=lambda n: n.endswith(".txt"),
                           legacy=lambda d: {"a.txt"} if (d / "a.txt").is_file() else None)
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old")
    with publishing(out, legacy_writer) as tmp:
        (tmp / "a.txt").write_text("new")
    assert (out / "a.txt").read_text() == "new"


@pytest.mark.parametrize("make", ["symlink", "dangling", "file", "under-file"])
def test_unusable_output_paths_are_refused_before_any_work(tmp_path, make):
    target = tmp_path / "real"
    target.mkdir()
    out = tmp_path / "out"
    fragment = {"symlink": "is a symbolic link", "dangling": "is a dangling symbolic link",
                "file": "exists and is not a directory", "under-file": "is a file"}[make]
    if make == "symlink":
        out.symlink_to(target)
    elif make == "dangling":
        out.symlink_to(tmp_path / "nowhere")
    elif make == "file":
        out.write_text("x")
    else:
        (tmp_path / "f").write_text("x")
        out = tmp_path / "f" / "sub"
    with pytest.raises(OutputError, match=fragment):
        check_output_path(out)
    with pytest.raises(OutputError, match=fragment):
        publish(out, {"a.txt": "1"})
    assert list(target.iterdir()) == []


def test_publish_rejects_entries_its_writer_does_not_write(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(OutputError, match="unexpected entry"):
        with publishing(out, WRITER) as tmp:
            (tmp / "model.pkl").write_bytes(b"x")
    assert not out.exists() and not hidden(tmp_path)


# ------------------------------------------------------------------------------ after a kill
def test_a_kill_between_the_two_renames_leaves_the_old_output_restored_next_time(tmp_path, monkeypatch):
    out = tmp_path / "out"
    publish(out, {"a.txt": "old"})
    real_rename = os.rename
    calls = []

    def rename(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # the new directory onto `out`, after the old one was moved aside
            raise KeyboardInterrupt  # stands for a kill: no clean-up code may run
        return real_rename(src, dst)

    tmp = new_publish_tmp(out)
    (tmp / "a.txt").write_text("new")
    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        publish_dir(tmp, out, WRITER)
    monkeypatch.undo()
    # the except-branch puts the old output back at once
    assert (out / "a.txt").read_text() == "old"


def test_a_killed_runs_leftovers_are_cleaned_and_the_old_output_put_back(tmp_path):
    out = tmp_path / "out"
    publish(out, {"a.txt": "old"})
    old = tmp_path / ".out.needle-mj-0123abcd.old"
    os.rename(out, old)  # as a kill -9 between the two renames leaves it
    tmp = tmp_path / ".out.needle-mj-89abcdef.tmp"
    tmp.mkdir()
    (tmp / "a.txt").write_text("half")
    users = tmp_path / ".out.mine.tmp"  # not our naming pattern: never touched
    users.mkdir()
    with output_lock(out):
        prepare_publish(out, WRITER)
    assert (out / "a.txt").read_text() == "old"
    assert hidden(tmp_path) == [".out.mine.tmp"]


# ------------------------------------------------------------------------------ locking
def test_a_second_writer_fails_at_once_naming_the_holders_pid(tmp_path):
    out = tmp_path / "out"
    with lock_held_by_another_process(out) as holder:
        with pytest.raises(OutputError, match=rf"{out} is being written by another needle-mj process \(pid {holder.pid}\)"):
            with output_lock(out):
                pass
    with output_lock(out):  # released when the holder ended
        pass
    assert not lock_file_for(out).exists()


def test_another_thread_is_refused_but_the_same_thread_may_nest(tmp_path):
    out = tmp_path / "out"
    errors = []
    with output_lock(out):
        with output_lock(out):  # nested: reproduce's stages, train's writer
            pass
        t = threading.Thread(target=lambda: errors.append(_try_lock(out)))
        t.start()
        t.join()
    assert errors and "is being written by another needle-mj process" in errors[0]


def _try_lock(out):
    try:
        with output_lock(out):
            return None
    except OutputError as err:
        return str(err)


def test_a_lock_file_left_by_a_killed_process_does_not_block(tmp_path):
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-c", "import os\nfrom needle_mj.io import output_lock\n"
                          f"with output_lock({str(out)!r}):\n    os._exit(9)"])
    assert res.returncode == 9 and lock_file_for(out).exists()  # stale file, but no lock
    with output_lock(out):
        pass


def test_an_output_that_recorded_no_files_is_still_ours(tmp_path):
    out = tmp_path / "out"
    publish(out, {})
    assert sorted(p.name for p in out.iterdir()) == [OWNERSHIP_FILE]
    publish(out, {"a.txt": "1"})
    assert (out / "a.txt").read_text() == "1"
