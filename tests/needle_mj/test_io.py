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


# ------------------------------------------------------------------------------ the rule (issue 24)
def test_a_path_that_holds_something_is_refused_unless_its_command_recognises_it(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    check_output_path(d)  # empty: nothing to lose
    (d / "x").write_text("mine")
    with pytest.raises(OutputError, match=r"exists and is not empty; refusing to touch it"):
        check_output_path(d)
    with pytest.raises(OutputError, match=r"--out .*/d holds no marker; refusing to touch it: choose another --out"):
        check_output_path(d, ours=lambda p: None if (p / "marker").is_file() else "holds no marker")
    (d / "marker").write_text("")
    check_output_path(d, ours=lambda p: None if (p / "marker").is_file() else "holds no marker")
    f = tmp_path / "f.onnx"
    check_output_path(f, kind="file")  # absent
    f.write_text("mine")
    with pytest.raises(OutputError, match="exists; refusing to touch it"):
        check_output_path(f, kind="file")
    with pytest.raises(OutputError, match="exists and is a directory; give a file name"):
        check_output_path(d, kind="file")
    assert f.read_text() == "mine" and sorted(p.name for p in d.iterdir()) == ["marker", "x"]


@pytest.mark.parametrize("kind", ["dir", "file"])
def test_an_output_inside_another_commands_output_is_refused(tmp_path, kind):
    owned = tmp_path / "model"
    publish(owned, {"a.txt": "1"})
    before = snapshot(owned)
    for out in (owned / "x.onnx", owned / "new" / "deeper"):
        with pytest.raises(OutputError, match=r"lies inside .*/model, an output of needle-mj demo-writer"):
            check_output_path(out, kind=kind)
    assert snapshot(owned) == before


def test_a_path_that_is_not_utf8_is_refused_and_named_readably(tmp_path):
    out = tmp_path / "bad\udcffname"  # the bytes b"bad\xffname", as Python sees them in argv
    with pytest.raises(OutputError, match=r"bad\\xffname is not valid UTF-8") as err:
        check_output_path(out)
    str(err.value).encode("utf-8")  # the message itself can be printed
    with pytest.raises(OutputError, match="not valid UTF-8"):
        publish(out, {"a.txt": "1"})
    assert list(tmp_path.iterdir()) == []


def test_a_lock_file_that_is_a_link_is_refused_and_its_target_kept(tmp_path):
    target = tmp_path / "target.txt"
    target.write_text("keep")
    out = tmp_path / "out"
    lock_file_for(out).symlink_to(target)
    with pytest.raises(OutputError, match="is a symbolic link"):
        with output_lock(out):
            pass
    assert target.read_text() == "keep" and lock_file_for(out).is_symlink()


def test_owned_file_adds_to_its_own_directory_and_refuses_anything_else(tmp_path):
    from needle_mj.io import owned_file

    out = tmp_path / "rec"
    for name, text in (("a.txt", "1"), ("b.txt", "2"), ("a.txt", "3")):
        with owned_file(out, name, WRITER) as tmp:
            tmp.write_text(text)
    assert {p.name: p.read_text() for p in out.iterdir() if p.suffix == ".txt"} == {"a.txt": "3", "b.txt": "2"}
    assert json.loads((out / OWNERSHIP_FILE).read_text())["files"] == ["a.txt", "b.txt"]
    (out / ".b.txt.abcd1234.tmp").write_text("half")  # what a kill -9 inside atomic_path leaves
    with owned_file(out, "c.txt", WRITER) as tmp:
        tmp.write_text("4")
    assert sorted(p.name for p in out.iterdir()) == [OWNERSHIP_FILE, "a.txt", "b.txt", "c.txt"]
    (out / "notes.txt").write_text("mine")  # not recorded: foreign, although a name we could write
    with pytest.raises(OutputError, match=r"did not write \(notes.txt\)"):
        with owned_file(out, "notes.txt", WRITER) as tmp:
            tmp.write_text("5")
    assert (out / "notes.txt").read_text() == "mine"
    (out / "notes.txt").unlink()
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "a.txt").write_text("mine")
    with pytest.raises(OutputError, match="exists and is not a demo output"):
        with owned_file(plain, "a.txt", WRITER) as tmp:
            tmp.write_text("6")
    assert snapshot(plain) == {"a.txt": b"mine"}
    with pytest.raises(KeyError):  # a failure while writing: nothing of it stays
        with owned_file(out, "d.txt", WRITER) as tmp:
            tmp.write_text("half")
            raise KeyError
    assert not (out / "d.txt").exists() and not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_a_write_error_names_the_final_file_not_a_temporary(tmp_path, monkeypatch):
    """Issue 24, defect 18: write(2)'s ENOSPC names no file ("cannot write: No space left on
    device"); an error on a temporary named a path the user never sees."""
    import errno
    import pathlib

    from needle_mj.io import atomic_path

    def full(self, data, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(pathlib.Path, "write_text", full)
        with pytest.raises(OSError) as err:
            with atomic_path(tmp_path / "f.json") as tmp:
                tmp.write_text("x")
        assert err.value.errno == errno.ENOSPC and err.value.filename == str(tmp_path / "f.json")
        out = tmp_path / "out"
        with pytest.raises(OSError) as err:
            publish(out, {"a.txt": "1"})  # written straight into the temporary directory
        assert err.value.filename == str(out)
    with pytest.raises(OSError) as err:
        with publishing(out, WRITER) as tmp:
            (tmp / "sub" / "a.txt").write_text("x")  # named, but inside the temporary directory
    assert err.value.filename == str(out / "sub" / "a.txt")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ every command that takes --out
DIR, FILE = "dir", "file"
WALK = {
    # command: (arguments before --out, with {ds} a tiny dataset and {model} a model; the output's kind;
    #           for a file, its suffix and its sidecar's)
    "demo": (["demo", "--insertions", "1", "--depth-mm", "5"], DIR),
    "generate": (["generate", "--tissue", "gelatin", "--insertions", "1", "--seed", "0"], DIR),
    "train": (["train", "{ds}", "--epochs", "1", "--no-tune-ekf", "--threads", "1", "--hidden-size", "4"], DIR),
    "evaluate": (["evaluate", "--trials", "1", "--estimators", "rigid", "--no-figures", "--no-recordings"], DIR),
    "reproduce": (["reproduce", "--quick"], DIR),
    "import": (["import", "needle-mj", "{ds}"], DIR),
    "subset": (["subset", "{ds}"], DIR),
    "replay": (["replay", "{ds}", "--tissue", "gelatin"], DIR),
    "calibrate": (["calibrate", "{ds}", "--max-evals", "1"], (FILE, ".toml", ".calibration.json")),
    "export": (["export", "{model}"], (FILE, ".onnx", ".json")),
    "benchmark": (["benchmark", "rigid"], DIR),
    "learning-curve": (["learning-curve", "{ds}", "--sim", "gelatin", "--sim-insertions", "2"], DIR),
}
CASES = ["link to a directory", "link to a file", "dangling link", "foreign", "foreign sidecar", "not UTF-8",
         "inside another output"]


def commands_with_out() -> set[str]:
    """Every command of the app (its plugins included) that has an --out option."""
    import typer.main

    from needle_mj.cli.app import app

    group = typer.main.get_command(app)
    return {name for name, cmd in group.commands.items() if any("--out" in getattr(p, "opts", ()) for p in cmd.params)}


def test_the_walk_covers_every_command_that_takes_out():
    assert commands_with_out() == set(WALK), "a command with --out is missing from WALK (or WALK names a gone one)"


@pytest.fixture(scope="module")
def walk_inputs(tmp_path_factory):
    from estimation.lstm import Architecture
    from tests.estimation.helpers import open_loop_dataset
    from tests.estimation.test_onnx_export import random_model

    d = tmp_path_factory.mktemp("walk_inputs")
    ds = open_loop_dataset(d / "ds", 3, seed=5, depth_range_m=(0.010, 0.012))
    return {"ds": str(ds), "model": str(random_model(d / "model", Architecture(hidden_size=4, fc_size=4)))}


def tree(root):
    """Everything under `root` without following links: kind, link target or bytes."""
    found = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = os.path.join(dirpath, name)
            rel = os.path.relpath(p, root)
            if os.path.islink(p):
                found[rel] = ("link", os.readlink(p))
            elif os.path.isdir(p):
                found[rel] = ("dir",)
            else:
                with open(p, "rb") as fh:
                    found[rel] = ("file", fh.read())
    return found


def _case(w, kind, case):
    """Set up `case` in the empty directory `w`; returns the --out to give."""
    suffix, side = (kind[1], kind[2]) if kind != DIR else ("", "")
    if case == "link to a directory":
        (w / "target").mkdir()  # empty: the worst case, where writing through the link would succeed
        (w / f"out{suffix}").symlink_to(w / "target")
    elif case == "link to a file":
        (w / "target.txt").write_text("mine")
        (w / f"out{suffix}").symlink_to(w / "target.txt")
    elif case == "dangling link":
        (w / f"out{suffix}").symlink_to(w / "nowhere")
    elif case == "foreign":
        if kind == DIR:
            (w / "out").mkdir()
            (w / "out" / "mine.txt").write_text("mine")
        else:
            (w / f"out{suffix}").write_text("mine")
    elif case == "foreign sidecar":
        (w / f"out{side}").write_text("mine")
    elif case == "not UTF-8":
        return w / f"bad\udcffname{suffix}"
    elif case == "inside another output":
        publish(w / "owned", {"a.txt": "1"})
        return w / "owned" / f"out{suffix}"
    return w / f"out{suffix}"


@pytest.mark.parametrize("command,case", [(c, k) for c in sorted(WALK) for k in CASES
                                          if not (k == "foreign sidecar" and WALK[c][1] == DIR)])
def test_every_command_refuses_an_out_it_may_not_write_and_touches_nothing(command, case, walk_inputs, tmp_path):
    """Issue 24, "one rule for outputs": no command replaces a file or writes into a directory
    it did not create (needle_mj.io.check_output_path), and none writes through a symbolic link.
    Each refusal comes before any work, so tiny inputs do."""
    from typer.testing import CliRunner

    from needle_mj.cli.app import app

    args, kind = WALK[command]
    w = tmp_path / "w"
    w.mkdir()
    out = _case(w, kind, case)
    before = tree(tmp_path)
    res = CliRunner().invoke(app, [a.format(**walk_inputs) for a in args] + ["--out", str(out)])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2, (res.exit_code, res.stderr, res.exception)
    assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr
    assert tree(tmp_path) == before  # the link, its target, the foreign file: all as they were


# ------------------------------------------------------------------------------ issue 24's defects, as a user meets them
@pytest.mark.parametrize("command", ["import", "subset", "learning-curve"])
def test_a_linked_out_directory_is_not_written_through(command, walk_inputs, tmp_path):
    """Defect 2: `ln -s /some/dir L; needle-mj subset ds6 --out L` put manifest.json and data/ in
    the link's target (import and learning-curve too)."""
    from tests.cli import assert_refused, invoke

    target = tmp_path / "some_dir"
    target.mkdir()
    link = tmp_path / "L"
    link.symlink_to(target)
    args = [a.format(**walk_inputs) for a in WALK[command][0]]
    assert_refused(invoke(*args, "--out", str(link)), "is a symbolic link")
    assert list(target.iterdir()) == [] and link.is_symlink()


def test_demo_never_replaces_a_recording_it_did_not_write(tmp_path):
    """Defect 3: `mkdir dm1; echo mine > dm1/demo_gelatin_seed0.rrd; needle-mj demo ... --out dm1`
    replaced the file. Its own recordings are kept and replaced, one per preset and seed."""
    from tests.cli import assert_refused, invoke

    dm1 = tmp_path / "dm1"
    dm1.mkdir()
    (dm1 / "demo_gelatin_seed0.rrd").write_text("mine\n")
    assert_refused(invoke("demo", "--insertions", "1", "--depth-mm", "10", "--out", str(dm1)), "is not a demo directory")
    assert (dm1 / "demo_gelatin_seed0.rrd").read_text() == "mine\n" and [p.name for p in dm1.iterdir()] == ["demo_gelatin_seed0.rrd"]
    dm2 = tmp_path / "dm2"
    for seed in ("0", "1", "0"):
        res = invoke("demo", "--insertions", "1", "--depth-mm", "5", "--seed", seed, "--out", str(dm2))
        assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in dm2.iterdir()) == [OWNERSHIP_FILE, "demo_gelatin_seed0.rrd", "demo_gelatin_seed1.rrd"]


def test_a_non_utf8_out_is_refused_before_generate_creates_anything(tmp_path):
    """Defect 21: generate failed on a non-UTF-8 --out only after creating manifest.json and data/."""
    from tests.cli import assert_refused, invoke

    res = invoke("generate", "--tissue", "gelatin", "--insertions", "1", "--seed", "0", "--out", str(tmp_path / "bad\udcffdir"))
    assert_refused(res, r"bad\xffdir is not valid UTF-8")
    assert list(tmp_path.iterdir()) == []
