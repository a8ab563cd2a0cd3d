"""Atomic writers, safe readers, report folders, the output lock and stale temporaries."""

import json
import os
import time

import numpy as np
import pytest

from ccm_casadi import storage
from ccm_casadi.errors import CacheError
from ccm_casadi.storage import OutputError


def _umask():
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_atomic_writers_leave_no_partial_file_and_use_the_umask(tmp_path):
    storage.write_json(tmp_path / "a.json", {"x": np.float64(1.5), "v": np.arange(3)})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1.5, "v": [0, 1, 2]}
    storage.write_npz(tmp_path / "w.npz", weights=np.ones(3), key=np.array("k"))
    assert storage.read_npz(tmp_path / "w.npz", {"weights": "f", "key": "U"})["key"] == "k"
    storage.write_text(tmp_path / "t.txt", "hello")
    assert (tmp_path / "t.txt").read_text() == "hello"
    for name in ("a.json", "w.npz", "t.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~_umask()
    # a writer that fails half way keeps the old file and leaves no temporary behind
    with pytest.raises(TypeError):
        storage.write_json(tmp_path / "a.json", {"bad": object()})
    assert json.loads((tmp_path / "a.json").read_text())["x"] == 1.5
    with pytest.raises(TypeError, match="object"):
        storage.write_npz(tmp_path / "w.npz", weights=np.array([{}, 1], dtype=object))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "t.txt", "w.npz"]


def _good_npz(path):
    np.savez(path, weights=np.ones(4), key=np.array("abc"))
    return path.read_bytes()


@pytest.mark.parametrize("corrupt", ["missing", "empty", "truncated", "garbage", "npy",
                                     "object", "no_weights", "int_weights"])
def test_read_npz_turns_every_unreadable_file_into_a_cache_error(tmp_path, corrupt):
    path = tmp_path / "weights.npz"
    good = _good_npz(path)
    if corrupt == "missing":
        path.unlink()
    elif corrupt == "empty":
        path.write_bytes(b"")
    elif corrupt == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif corrupt == "garbage":
        path.write_bytes(os.urandom(500))
    elif corrupt == "npy":
        with open(path, "wb") as f:
            np.save(f, np.ones(3))
    elif corrupt == "object":
        np.savez(path, weights=np.array([{"a": 1}, None], dtype=object), key=np.array("abc"))
    elif corrupt == "no_weights":
        np.savez(path, key=np.array("abc"))
    elif corrupt == "int_weights":
        np.savez(path, weights=np.arange(4), key=np.array("abc"))
    with pytest.raises(CacheError) as info:
        storage.read_npz(path, {"weights": "f", "key": "U"})
    msg = str(info.value)
    assert str(path) in msg and "\n" not in msg


@pytest.mark.parametrize("text, kind", [("", dict), ('{"rounds": [1, 2', dict), ("[]", dict),
                                        ("{}", list), ("\xff\xfe", dict), ("nul", dict)])
def test_read_json_turns_every_unreadable_file_into_a_cache_error(tmp_path, text, kind):
    path = tmp_path / "training_log.json"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(CacheError, match="training_log.json"):
        storage.read_json(path, kind)
    with pytest.raises(CacheError, match="missing"):
        storage.read_json(tmp_path / "absent.json")


def test_weights_digest_binds_weights_to_key():
    w = np.linspace(0, 1, 7)
    d = storage.weights_digest(w, "key")
    assert d == storage.weights_digest(w.copy(), "key")
    assert d != storage.weights_digest(w, "other")
    w2 = w.copy()
    w2[3] += 1e-12
    assert d != storage.weights_digest(w2, "key")


def _report(folder, extra=()):
    folder.mkdir()
    (folder / "report.md").write_text("# r\n")
    (folder / "c").mkdir()
    (folder / "c" / "ccm_controller.c").write_text("int x;\n")
    for name in extra:
        (folder / name).write_text("user data\n")
    storage.write_report_marker(folder, "0")
    return folder


def test_check_output_accepts_only_new_empty_or_package_folders(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    storage.check_output(tmp_path / "new" / "deeper")   # does not exist yet
    (tmp_path / "empty").mkdir()
    storage.check_output(tmp_path / "empty")
    rep = _report(tmp_path / "rep")
    storage.check_output(rep)
    (rep / "thesis.txt").write_text("mine")            # a user's file added later
    with pytest.raises(OutputError, match="thesis.txt"):
        storage.check_output(rep)
    user = tmp_path / "data"
    user.mkdir()
    (user / "thesis.txt").write_text("mine")
    with pytest.raises(OutputError, match="not a report folder.*thesis.txt"):
        storage.check_output(user)
    with pytest.raises(OutputError, match="working directory"):
        storage.check_output(".")
    with pytest.raises(OutputError, match="working directory"):
        storage.check_output(tmp_path.parent)
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        storage.check_output(tmp_path / "f")
    with pytest.raises(OutputError, match="is a file"):
        storage.check_output(tmp_path / "f" / "sub")
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    with pytest.raises(OutputError, match="symbolic link"):
        storage.check_output(tmp_path / "link")
    # a legacy report folder: no marker, a summary.json with the package's keys
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "summary.json").write_text(json.dumps({k: 0 for k in storage.SUMMARY_KEYS}))
    (legacy / "states.png").write_bytes(b"png")
    storage.check_output(legacy)
    assert storage.is_report_folder(legacy) and storage.is_report_folder(rep)
    (legacy / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="notes.txt"):
        storage.check_output(legacy)
    (legacy / "summary.json").write_text("{}")
    assert not storage.is_report_folder(legacy)
    assert (user / "thesis.txt").read_text() == "mine"


def test_check_output_refuses_read_only_folders(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(OutputError, match="read-only"):
            storage.check_output(ro)
        with pytest.raises(OutputError, match="read-only"):
            storage.check_output(ro / "out")
    finally:
        ro.chmod(0o755)


def test_install_report_replaces_only_package_files(tmp_path):
    out = _report(tmp_path / "out")
    tmp = storage.make_temporary(out)
    assert tmp.stat().st_mode & 0o777 == 0o777 & ~_umask()
    (tmp / "report.md").write_text("new\n")
    storage.write_report_marker(tmp, "0")
    out.chmod(0o750)   # the user's choice of permissions is kept (found by a review)
    storage.install_report(tmp, out)
    assert (out / "report.md").read_text() == "new\n" and not tmp.exists()
    assert out.stat().st_mode & 0o777 == 0o750
    assert not (out / "c").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    # a report folder a user has put a file into since is not replaced
    tmp = storage.make_temporary(out)
    storage.write_report_marker(tmp, "0")
    (out / "mine.txt").write_text("mine")
    with pytest.raises(OutputError, match="mine.txt"):
        storage.install_report(tmp, out)
    assert (out / "mine.txt").read_text() == "mine"
    # removing a report folder leaves what the package did not write
    left = storage.remove_report_folder(out)
    assert left == ["mine.txt"] and (out / "mine.txt").is_file()


def test_output_lock_refuses_a_second_holder_and_cleans_up(tmp_path):
    out = tmp_path / "out"
    with storage.OutputLock(out) as lock:
        assert storage.lock_path(out).is_file() and lock.acquired <= time.time()
        with pytest.raises(OutputError, match="another run"):
            storage.OutputLock(out).acquire()
    assert not storage.lock_path(out).exists()
    with storage.OutputLock(out):   # free again
        pass


@pytest.mark.parametrize("kind", ["file", "long digits", "symlink", "folder"])
def test_output_lock_never_touches_a_file_that_is_not_a_lock(tmp_path, kind):
    """Found by a review: a user's ``.out.lock`` was overwritten with the pid and removed,
    and through a symbolic link the pid went into the link's target."""
    out = tmp_path / "out"
    lock, target = storage.lock_path(out), tmp_path / "precious.txt"
    target.write_text("precious\n")
    if kind == "file":
        lock.write_text("my notes\n")
    elif kind == "long digits":
        lock.write_text("7" * 300)
    elif kind == "symlink":
        lock.symlink_to(target)
    else:
        lock.mkdir()
    before = {p.name: (p.read_bytes() if p.is_file() else None) for p in tmp_path.iterdir()}
    with pytest.raises(OutputError, match="not a lock file"):
        storage.OutputLock(out).acquire()
    after = {p.name: (p.read_bytes() if p.is_file() else None) for p in tmp_path.iterdir()}
    assert after == before and os.path.lexists(lock)


@pytest.mark.parametrize("stale", ["", "12345\n", "ccm_casadi output lock, process 12345\n"])
def test_output_lock_takes_over_a_stale_lock_of_the_package(tmp_path, stale):
    out = tmp_path / "out"
    storage.lock_path(out).write_text(stale)   # left by a run that was killed
    with storage.OutputLock(out):
        assert storage.lock_path(out).read_text() == (
            f"ccm_casadi output lock, process {os.getpid()}\n")
    assert not storage.lock_path(out).exists()


def test_stale_temporaries_are_removed_but_nothing_else(tmp_path):
    out = tmp_path / "out"
    stale = storage.make_temporary(out)
    (stale / "weights.npz").write_bytes(b"half")
    old = time.time() - 100
    os.utime(stale / storage.REPORT_MARKER, (old, old))
    user = tmp_path / ".out.tmp-user"           # same pattern, no marker: not ours
    user.mkdir()
    (user / "keep.txt").write_text("mine")
    other = storage.make_temporary(tmp_path / "other")   # another output's temporary
    os.utime(other / storage.REPORT_MARKER, (old, old))
    fresh = storage.make_temporary(out)         # made after the lock was taken: live
    lookalike = storage.make_temporary(tmp_path / "out.tmp-x")   # another output's
    os.utime(lookalike / storage.REPORT_MARKER, (old, old))
    part = tmp_path / ".out.checkpoint.npz.abc.part"
    part.write_bytes(b"x")
    os.utime(part, (old, old))
    removed = storage.remove_stale_temporaries(out, before=time.time() - 10)
    assert removed == [stale]
    assert not stale.exists() and not part.exists()
    assert (user / "keep.txt").is_file() and other.is_dir() and fresh.is_dir()
    assert lookalike.is_dir() and lookalike.name.startswith(".out.tmp-x.tmp-")


def test_a_report_written_before_the_marker_is_replaced(tmp_path):
    out = tmp_path / "paper_example"
    (out / "c").mkdir(parents=True)
    (out / "summary.json").write_text(json.dumps({k: 0 for k in storage.SUMMARY_KEYS}))
    for name in ("report.md", "states.png", "log_estimator_on.csv", "weights.npz",
                 "c/Makefile", "c/ccm_controller.c"):
        (out / name).write_text("old")
    tmp = storage.make_temporary(out)
    (tmp / "report.md").write_text("new")
    storage.write_report_marker(tmp, "0")
    storage.install_report(tmp, out)
    assert sorted(p.name for p in out.iterdir()) == [storage.REPORT_MARKER, "report.md"]
    assert [p.name for p in tmp_path.iterdir()] == ["paper_example"]


def test_check_replaceable_passes_only_an_earlier_output(tmp_path):
    md, js = tmp_path / "table.md", tmp_path / "table.json"
    storage.check_replaceable(md, title="# Table")          # missing: nothing to replace
    md.write_text("# Table (paper_example)\n| a |\n")
    js.write_text(json.dumps([{"domain": "nominal", "level": 0.26}]))
    storage.check_replaceable(md, title="# Table")
    storage.check_replaceable(js, keys=("domain", "level"))
    link = tmp_path / "link.md"
    link.symlink_to(md)
    afile = tmp_path / "afile"
    afile.write_text("mine\n")
    for path, kw in ((md, {"title": "# Other"}), (js, {"keys": ("rows",)}),
                     (link, {"title": "# Table"}), (tmp_path, {"title": "# Table"}),
                     (afile / "table.md", {"title": "# Table"})):
        with pytest.raises(OutputError):
            storage.check_replaceable(path, **kw)
    md.write_bytes(b"\xff\xfe not text")
    with pytest.raises(OutputError, match="refusing to replace"):
        storage.check_replaceable(md, title="# Table")
