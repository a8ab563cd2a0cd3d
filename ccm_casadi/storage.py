"""Files on disk: atomic writers, safe readers, report folders and their lock.

Every file the package caches (the trained pair, its training log, the
training checkpoint) is written atomically: into a temporary name in the same
folder, flushed to disk with ``fsync``, then renamed over the target with
:func:`os.replace`, so a reader sees the old file or the new one, never half of
one. The readers turn any unreadable file (empty, truncated, not an npz or
JSON file, a missing key, pickled object data, a value of the wrong type) into
a :class:`~ccm_casadi.errors.CacheError` naming the file.

A report folder holds a marker file, :data:`REPORT_MARKER`, listing the files
the package wrote into it. An existing output folder is replaced only when it
is such a folder (or one of the committed report folders written before the
marker existed, recognised by its ``summary.json``) and holds nothing else;
anything else is refused with :class:`OutputError` before any work is done.
Two runs writing the same output folder are kept apart by :class:`OutputLock`.
"""

from __future__ import annotations

import errno
import fcntl
import fnmatch
import glob
import hashlib
import json
import os
import re
import secrets
import shutil
import stat
import tempfile
import time
from pathlib import Path

import numpy as np

from .errors import CacheError, CcmError

__all__ = ["OutputError", "REPORT_MARKER", "MARKER_SCHEMA", "SUMMARY_KEYS", "write_bytes",
           "write_text", "write_json", "json_text", "write_npz", "read_json", "read_npz",
           "weights_digest", "check_fields", "check_output", "check_replaceable",
           "is_report_folder", "make_temporary", "write_report_marker", "written_since",
           "install_report", "remove_report_folder", "remove_stale_temporaries", "OutputLock",
           "lock_path"]

#: Name of the marker file in every folder the package writes.
REPORT_MARKER = ".ccm_casadi_report"
#: Version of the marker's content.
MARKER_SCHEMA = 1
#: Keys of ``summary.json`` that identify a report folder written before the marker.
SUMMARY_KEYS = frozenset({"scenario", "beta", "beta_certified", "training", "closed_loop",
                          "faults", "versions", "command"})
# files of a report folder written before the marker existed (relative POSIX paths)
_LEGACY_FILES = ("report.md", "summary.json", "training_log.json", "weights.npz",
                 "metric.casadi", "benchmark.json", "*.png", "log_*.csv", "c/ccm_controller.c",
                 "c/ccm_controller.h", "c/example_main.c", "c/Makefile")
_PACKAGE = "ccm_casadi"


class OutputError(CcmError, ValueError):
    """The output folder cannot be written or must not be replaced."""


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ---------------------------------------------------------------- atomic writers

def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically.

    Parameters
    ----------
    path : str or Path
        Target file; its folder must exist.
    data : bytes
        The content.
    """
    _atomic(path, lambda f: f.write(data))


def write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically.

    Parameters
    ----------
    path : str or Path
        Target file; its folder must exist.
    text : str
        The content.
    """
    write_bytes(path, text.encode("utf-8"))


def write_json(path, obj, indent: int | None = 1) -> None:
    """Write ``obj`` as JSON to ``path`` atomically.

    Parameters
    ----------
    path : str or Path
        Target file; its folder must exist.
    obj : object
        JSON-serialisable data (numpy scalars and arrays are converted).
    indent : int or None
        Indentation of the JSON text.
    """
    write_text(path, json_text(obj, indent))


def json_text(obj, indent: int | None = None, sort_keys: bool = False) -> str:
    """``obj`` as JSON text, numpy scalars and arrays converted to plain values.

    Parameters
    ----------
    obj : object
        The data.
    indent : int or None
        Indentation of the JSON text.
    sort_keys : bool
        Write every table's keys in sorted order (a canonical text, e.g. to hash).

    Returns
    -------
    str
    """
    return json.dumps(obj, indent=indent, default=_json_default, sort_keys=sort_keys)


def write_npz(path, **arrays) -> None:
    """Write arrays to an uncompressed ``.npz`` file atomically.

    Parameters
    ----------
    path : str or Path
        Target file; its folder must exist.
    **arrays : array_like
        The arrays by name (object arrays are refused, since they would need
        pickling to be read back).
    """
    packed = {}
    for name, value in arrays.items():
        a = np.asarray(value)
        if a.dtype == object:
            raise TypeError(f"{path}: array {name!r} has dtype object, which cannot be stored "
                            "without pickling")
        packed[name] = a
    _atomic(path, lambda f: np.savez(f, **packed))


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def _atomic(path, write) -> None:
    path = Path(path)
    folder = path.parent
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name.lstrip('.')}.", suffix=".part", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
            os.fchmod(f.fileno(), 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(folder)


def _fsync_dir(folder) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platform without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


# ---------------------------------------------------------------- safe readers

def read_json(path, kind: type = dict):
    """Read a JSON file whose top level is of type ``kind``.

    Parameters
    ----------
    path : str or Path
        The file.
    kind : type
        Expected type of the top-level value (``dict`` or ``list``).

    Returns
    -------
    object
        The parsed value.

    Raises
    ------
    CacheError
        If the file is missing, unreadable, not JSON, or of another type.
    """
    path = Path(path)
    try:
        value = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise CacheError(f"{path} is missing") from None
    except (OSError, ValueError) as exc:  # JSONDecodeError and UnicodeDecodeError
        raise CacheError(f"{path} is not a readable JSON file ({_one_line(exc)})") from exc
    if not isinstance(value, kind):
        raise CacheError(f"{path} holds a JSON {type(value).__name__}, expected a "
                         f"{kind.__name__}")
    return value


def check_fields(table, fields: dict, where: str, optional: dict | None = None) -> None:
    """Raise :class:`CacheError` unless ``table`` is a dict with ``fields`` of their types.

    Parameters
    ----------
    table : object
        A value read from a file.
    fields : dict
        Key -> type or tuple of types (``int`` never accepts a bool, ``float``
        accepts an int; ``type(None)`` allows null). Other keys are not checked.
    where : str
        What ``table`` is, for the message (e.g. ``"FILE: rounds[2]"``).
    optional : dict, optional
        Keys checked the same way where ``table`` holds them (it may lack them).

    Raises
    ------
    CacheError
        If ``table`` is not a dict, lacks a key or holds a value of another type.
    """
    if not isinstance(table, dict):
        raise CacheError(f"{where} is a {type(table).__name__}, not a table")
    present = {k: v for k, v in (optional or {}).items() if k in table}
    for key, kind in {**fields, **present}.items():
        if key not in table:
            raise CacheError(f"{where} has no {key!r}")
        if not _of_kind(table[key], kind if isinstance(kind, tuple) else (kind,)):
            raise CacheError(f"{where}: {key!r} is a {type(table[key]).__name__}")


def _of_kind(value, kinds: tuple) -> bool:
    if isinstance(value, bool):
        return bool in kinds
    if isinstance(value, int) and float in kinds:
        return True
    return isinstance(value, kinds)


def read_npz(path, required: dict | None = None) -> dict:
    """Read every array of an ``.npz`` file, without unpickling anything.

    Parameters
    ----------
    path : str or Path
        The file.
    required : dict, optional
        ``{name: kind}`` of arrays that must be present, ``kind`` a numpy
        dtype kind string (``"f"`` float, ``"iu"`` integer, ``"U"`` string,
        ``"fiu"`` any real number).

    Returns
    -------
    dict of ndarray

    Raises
    ------
    CacheError
        If the file is missing, empty, truncated, not an npz file, holds
        object (pickled) data, or lacks a required array or has it of another
        kind.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise CacheError(f"{path} is not an npz archive")
            arrays = {name: np.array(z[name]) for name in z.files}
    except CacheError:
        raise
    except FileNotFoundError:
        raise CacheError(f"{path} is missing") from None
    except AttributeError:  # np.load of a single .npy returns an ndarray: no context manager
        raise CacheError(f"{path} is not an npz archive") from None
    except Exception as exc:  # EOFError, BadZipFile, ValueError (pickled data), zlib.error, …
        raise CacheError(f"{path} is not a readable npz file ({_one_line(exc)})") from exc
    for name, kinds in (required or {}).items():
        if name not in arrays:
            raise CacheError(f"{path} has no array {name!r}")
        if arrays[name].dtype.kind not in kinds:
            raise CacheError(f"{path}: array {name!r} has dtype {arrays[name].dtype}, "
                             f"expected kind {kinds!r}")
    return arrays


def weights_digest(weights, key: str) -> str:
    """SHA-256 binding weights to the key they were trained for.

    Parameters
    ----------
    weights : array_like
        The weight vector (hashed as little-endian float64).
    key : str
        The design key.

    Returns
    -------
    str
        Hex digest.
    """
    w = np.ascontiguousarray(np.asarray(weights, dtype="<f8"))
    h = hashlib.sha256(key.encode("utf-8") + b"\0")
    h.update(str(w.shape).encode() + b"\0")
    h.update(w.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- report folders

def _marker(folder: Path):
    """The parsed marker of ``folder``, or None if absent or not the package's."""
    p = folder / REPORT_MARKER
    if not p.is_file() or p.is_symlink():
        return None
    try:
        m = read_json(p)
    except CacheError:
        return None
    if m.get("package") != _PACKAGE or not isinstance(m.get("schema"), int):
        return None
    return m


def written_since(folder, since: float) -> bool:
    """Whether ``folder`` is a report folder whose marker was written at ``since`` or later.

    Parameters
    ----------
    folder : str or Path
        A folder.
    since : float
        A ``time.time()``.

    Returns
    -------
    bool
    """
    marker = _marker(Path(folder))
    written = None if marker is None else marker.get("written")
    return isinstance(written, (int, float)) and written >= since


def _legacy_summary(folder: Path) -> bool:
    p = folder / "summary.json"
    if not p.is_file() or p.is_symlink():
        return False
    try:
        s = read_json(p)
    except CacheError:
        return False
    return SUMMARY_KEYS <= set(s)


def is_report_folder(folder) -> bool:
    """Whether ``folder`` is a finished report folder written by this package.

    Parameters
    ----------
    folder : str or Path
        A folder.

    Returns
    -------
    bool
        True for a real (not symlinked) folder with a report marker, or with a
        ``summary.json`` holding the package's keys (folders written before the
        marker existed).
    """
    folder = Path(folder)
    if folder.is_symlink() or not folder.is_dir():
        return False
    m = _marker(folder)
    if m is not None:
        return m.get("kind") == "report"
    return _legacy_summary(folder)


def _allowed_files(folder: Path):
    """Predicate of the relative paths the package wrote into ``folder`` (None: not a report)."""
    m = _marker(folder)
    if m is not None:
        files = m.get("files")
        if m.get("kind") != "report" or not isinstance(files, list):
            return None
        names = {f for f in files if isinstance(f, str)} | {REPORT_MARKER}
        return names.__contains__
    if _legacy_summary(folder):
        return lambda rel: any(fnmatch.fnmatchcase(rel, pat) and rel.count("/") == pat.count("/")
                               for pat in _LEGACY_FILES)
    return None


def _walk(folder: Path):
    """``(relative path, is_dir, is_plain)`` of everything below ``folder``, deepest first."""
    out = []
    for root, dirs, files in os.walk(folder, topdown=False, followlinks=False):
        base = Path(root)
        for name in files + dirs:
            p = base / name
            rel = p.relative_to(folder).as_posix()
            is_dir = p.is_dir() and not p.is_symlink()
            plain = is_dir or (p.is_file() and not p.is_symlink())
            out.append((rel, is_dir, plain))
    return out


def _foreign_file(folder: Path):
    """First entry of ``folder`` the package did not write; ``""`` if none."""
    allowed = _allowed_files(folder)
    if allowed is None:  # not a report: name a top-level entry (never walk a whole tree)
        names = sorted(os.listdir(folder))
        files = [n for n in names if not (folder / n).is_dir() or (folder / n).is_symlink()]
        return (files or names or [""])[0]
    for rel, is_dir, plain in sorted(_walk(folder)):
        if not is_dir and not (plain and allowed(rel)):
            return rel
    return ""


def _read_only(path: Path) -> bool:
    try:
        mode = path.stat().st_mode
    except OSError:
        return True
    return not os.access(path, os.W_OK | os.X_OK) or not mode & stat.S_IWUSR


def check_output(out) -> None:
    """Refuse an output folder that cannot be written or must not be replaced.

    Checked before any work: ``out`` must not be a symbolic link or a file,
    must not be the working directory or one of its parents, must be
    writable, and if it exists it must be empty or a report folder of this
    package holding only the files the package wrote; its parent (or the
    nearest existing ancestor) must be a writable folder.

    Parameters
    ----------
    out : str or Path
        The output folder.

    Raises
    ------
    OutputError
        With a one-line message naming the folder and the reason.
    """
    given = Path(out)
    if given.is_symlink():
        raise OutputError(f"--out {given} is a symbolic link; give a real folder")
    out = Path(os.path.abspath(given))
    cwd = Path.cwd().resolve()
    if out.exists() and (cwd == out.resolve() or out.resolve() in cwd.parents):
        raise OutputError(f"--out {given} is the working directory or one of its parents; "
                          "it would be replaced: give a folder of its own")
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {given} is a file, not a folder")
    ancestor = out.parent
    while not ancestor.exists():
        if ancestor.is_symlink():
            raise OutputError(f"--out {given}: {ancestor} is a dangling symbolic link")
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(f"--out {given}: {ancestor} is a file, not a folder")
    if _read_only(ancestor):
        raise OutputError(f"--out {given}: the folder {ancestor} is read-only")
    if not out.exists():
        return
    if _read_only(out):
        raise OutputError(f"--out {given} is a read-only folder")
    foreign = _foreign_file(out)
    if foreign:
        what = ("is not a report folder of ccm_casadi" if _allowed_files(out) is None
                else "holds files ccm_casadi did not write")
        raise OutputError(f"--out {given} {what} (it holds {foreign}); refusing to replace "
                          "it: give a new or empty folder, or remove it yourself")


def check_replaceable(path, *, title: str | None = None, keys=()) -> None:
    """Refuse, before any work, to replace a file that is not an earlier output of its writer.

    For the outputs of the benchmarks, which are files rather than report
    folders. A missing ``path`` passes. Otherwise it must be a regular file
    (not a folder or a symbolic link) and, with ``title``, a text whose first
    line starts with it (a markdown table's heading), or else a JSON object
    holding every key of ``keys`` (or a list whose first entry is one).

    Parameters
    ----------
    path : str or Path
        The output file.
    title : str, optional
        Start of the first line of a text output.
    keys : sequence of str
        Keys of a JSON output.

    Raises
    ------
    OutputError
        If ``path`` exists and is not such an output.
    """
    path = Path(path)
    folder = next((a for a in path.parents if os.path.lexists(a)), None)
    if folder is not None and not folder.is_dir():
        raise OutputError(f"{path}: {folder} is a file, not a folder")
    if not os.path.lexists(path):
        return
    ours = False
    if path.is_file() and not path.is_symlink():
        try:
            if title is not None:
                with open(path, encoding="utf-8") as fh:
                    ours = fh.readline().startswith(title)
            else:
                data = json.loads(path.read_text(encoding="utf-8"))
                row = data[0] if isinstance(data, list) and data else data
                ours = isinstance(row, dict) and all(k in row for k in keys)
        except (OSError, UnicodeDecodeError, ValueError):
            ours = False
    if not ours:
        raise OutputError(f"{path} exists and is not an earlier output of this benchmark; "
                          "refusing to replace it: give another path or remove it yourself")


def make_temporary(out) -> Path:
    """A new hidden temporary folder ``.NAME.tmp-*`` beside ``out``, marked as the package's.

    Parameters
    ----------
    out : Path
        The output folder it will replace.

    Returns
    -------
    Path
        The folder, with the permissions of the umask (not 0700).
    """
    out = Path(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    write_json(tmp / REPORT_MARKER, {"package": _PACKAGE, "schema": MARKER_SCHEMA,
                                     "kind": "temporary", "pid": os.getpid(),
                                     "created": time.time()})
    return tmp


def write_report_marker(folder, version: str = "") -> None:
    """Mark ``folder`` as a finished report folder listing every file in it.

    Parameters
    ----------
    folder : Path
        The finished report folder.
    version : str
        Version of the package that wrote it.
    """
    folder = Path(folder)
    files = sorted(rel for rel, is_dir, plain in _walk(folder)
                   if not is_dir and plain and rel != REPORT_MARKER)
    write_json(folder / REPORT_MARKER, {"package": _PACKAGE, "schema": MARKER_SCHEMA,
                                        "kind": "report", "version": version,
                                        "written": time.time(), "files": files})


def remove_report_folder(folder, warn=None) -> list:
    """Remove a report folder, but only the files the package wrote into it.

    Parameters
    ----------
    folder : Path
        A report folder of this package (or an empty folder).
    warn : callable, optional
        Receives a line if anything had to be left in place.

    Returns
    -------
    list of str
        Relative paths left in place (files the package did not write).
    """
    folder = Path(folder)
    allowed = _allowed_files(folder) or (lambda rel: False)
    left = []
    for rel, is_dir, plain in _walk(folder):
        p = folder / rel
        if is_dir:
            try:
                p.rmdir()
            except OSError:
                pass
        elif plain and allowed(rel):
            try:
                p.unlink()
            except OSError:  # e.g. a read-only subfolder: leave it, say so
                left.append(rel)
        else:
            left.append(rel)
    marker = folder / REPORT_MARKER
    if not left and marker.exists():
        marker.unlink()
    try:
        folder.rmdir()
    except OSError:
        if warn is not None:
            warn(f"left {folder} in place: it holds {', '.join(sorted(left)) or 'other files'}")
    return left


def install_report(tmp, out, warn=None) -> None:
    """Move the finished report folder ``tmp`` to ``out``, replacing a previous report.

    The previous report is first renamed aside (so ``out`` is never missing
    its files and a user's file is never removed), checked again, then
    removed file by file. The new folder takes the previous one's permissions.

    Parameters
    ----------
    tmp : Path
        The finished folder (beside ``out``).
    out : Path
        The output folder.
    warn : callable, optional
        Receives a line if part of the previous folder had to be left in place.

    Raises
    ------
    OutputError
        If ``out`` has changed since the run started into something that
        must not be replaced.
    """
    tmp, out = Path(tmp), Path(out)
    if not os.path.lexists(out):
        os.replace(tmp, out)
        return
    check_output(out)
    os.chmod(tmp, stat.S_IMODE(os.stat(out).st_mode))  # the folder keeps its permissions
    old = out.parent / f".{out.name}.tmp-old-{secrets.token_hex(4)}"
    os.rename(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    remove_report_folder(old, warn)


def remove_stale_temporaries(out, before: float, warn=None) -> list:
    """Remove the temporary folders a killed run of ``out`` left behind.

    Only hidden folders named ``.NAME.tmp-*`` beside ``out`` holding the
    package's marker written before ``before`` are removed (call this while
    holding the :class:`OutputLock` of ``out``, so no live run owns them),
    and stray ``.NAME.checkpoint.npz.*.part`` files of an interrupted write.

    Parameters
    ----------
    out : Path
        The output folder.
    before : float
        A time (``time.time()``); only folders marked earlier are stale.
    warn : callable, optional
        Receives a line for each folder removed.

    Returns
    -------
    list of Path
        The folders removed.
    """
    out = Path(out)
    removed = []
    pattern = glob.escape(f".{out.name}") + ".tmp-*"
    own = re.compile(re.escape(f".{out.name}.tmp-") + r"(old-)?[A-Za-z0-9_]+")
    for d in sorted(out.parent.glob(pattern)):
        if not own.fullmatch(d.name) or d.is_symlink() or not d.is_dir():
            continue  # e.g. the temporary folder of an output named "NAME.tmp-x"
        m = _marker(d)
        if m is None:
            continue
        try:
            if (d / REPORT_MARKER).stat().st_mtime >= before:
                continue
        except OSError:
            continue
        if m.get("kind") == "temporary":
            shutil.rmtree(d, ignore_errors=True)
        else:
            remove_report_folder(d, warn)
        if not d.exists():
            removed.append(d)
            if warn is not None:
                warn(f"removed {d}, a temporary folder an interrupted run left behind")
    part = glob.escape(f".{out.name}.checkpoint.npz") + ".*.part"
    for f in out.parent.glob(part):
        if f.is_file() and not f.is_symlink() and f.stat().st_mtime < before:
            f.unlink()
    return removed


#: What a lock file holds (``{pid}``: the holder's process id).
_LOCK_TEXT = "ccm_casadi output lock, process {pid}\n"
_LOCK_PATTERN = re.compile(rb"(ccm_casadi output lock, process )?[0-9]*\n?")


def _is_lock_text(data: bytes) -> bool:
    """Whether ``data`` is what a lock file of the package holds (also empty, or a bare pid)."""
    return _LOCK_PATTERN.fullmatch(data) is not None


def lock_path(out) -> Path:
    """The lock file of an output folder: ``.NAME.lock`` beside it.

    Parameters
    ----------
    out : Path
        The output folder.

    Returns
    -------
    Path
    """
    out = Path(out)
    return out.parent / f".{out.name}.lock"


class OutputLock:
    """Exclusive lock of an output folder (``fcntl.flock`` on :func:`lock_path`).

    A second run that targets the same folder is refused at once with
    :class:`OutputError` instead of waiting. The lock file is removed on
    release. A file at the lock's path that is not one of the package's lock
    files (a symbolic link, a folder, or a file holding anything but
    :data:`_LOCK_TEXT` or the bare process id older versions wrote) is
    refused, never opened for writing, truncated or removed.

    Parameters
    ----------
    out : Path
        The output folder (its parent must exist).

    Attributes
    ----------
    acquired : float
        ``time.time()`` when the lock was taken.
    """

    def __init__(self, out):
        self.out = Path(out)
        self.path = lock_path(self.out)
        self.acquired = None
        self._fd = None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> "OutputLock":
        """Take the lock.

        Returns
        -------
        OutputLock
            ``self``.

        Raises
        ------
        OutputError
            If another process holds it.
        """
        for _ in range(100):
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise OutputError(
                        f"--out {self.out}: another run is writing it (lock {self.path}); "
                        "wait for it to finish or choose another folder") from None
                raise
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:  # not a lock file its previous holder removed meanwhile
                os.ftruncate(fd, 0)
                os.write(fd, _LOCK_TEXT.format(pid=os.getpid()).encode())
                self._fd = fd
                self.acquired = time.time()
                return self
            os.close(fd)
        raise OutputError(f"--out {self.out}: cannot take the lock {self.path}")  # pragma: no cover

    def _open(self) -> int:
        """A descriptor of the lock file: created, or an existing lock file of the package."""
        mode = 0o666 & ~_umask()
        try:
            return os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode)
        except FileExistsError:
            pass
        refuse = (f"--out {self.out}: {self.path} beside it is not a lock file of "
                  f"{_PACKAGE}; refusing to touch it (move it away or choose another folder)")
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK)
        except FileNotFoundError:  # removed meanwhile: create it again
            return self._open()
        except OSError as exc:  # a symbolic link (ELOOP), a folder (EISDIR), ...
            raise OutputError(f"{refuse} ({_one_line(exc)})") from None
        try:
            data = os.pread(fd, 257, 0)
            ok = stat.S_ISREG(os.fstat(fd).st_mode) and len(data) <= 256 and _is_lock_text(data)
        except OSError:
            ok = False
        if not ok:
            os.close(fd)
            raise OutputError(refuse)
        return fd

    def release(self) -> None:
        """Remove the lock file and release the lock (nothing if not held)."""
        if self._fd is not None:
            try:
                os.unlink(self.path)
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None
