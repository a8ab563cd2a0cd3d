"""What a run reuses, and how each cached file is checked before it is.

A run (:mod:`ccm_casadi.run`) reuses three kinds of file it wrote before; each
is read with :mod:`ccm_casadi.storage`'s safe readers and checked field by
field, and one that fails a check is skipped with a warning (or refused, where
it may be a user's file), never trusted:

the trained pair
    ``weights.npz`` and ``training_log.json`` of the output folder, of a
    finished report folder beside it, or of a folder shipped with the package
    (:func:`find_pair`), reused when their design key is this run's;
the training checkpoint
    ``.NAME.checkpoint.npz`` beside the output folder (:func:`checkpoint_path`),
    the whole training state, to resume an interrupted training;
the verified certificate
    the entries of ``verification.json`` (:func:`saved_verifications`), keyed by
    :func:`verification_key` and sealed with the SHA-256 of each
    (:func:`sealed`).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import storage
from .errors import CacheError
from .network import MetricNetwork
from .verify import VERIFIER_VERSION

__all__ = ["ForeignPair", "read_training_log", "load_pair", "cache_sources", "find_pair",
           "checkpoint_path", "write_checkpoint", "read_checkpoint", "check_state_format",
           "check_checkpoint_owner", "VERIFICATION_FORMAT", "verification_key",
           "saved_verifications", "entry_digest", "sealed", "check_entry"]


class ForeignPair(CacheError):
    """A readable pair trained for another problem or design."""


# what report.py reads from a training log (key -> accepted types; storage.check_fields)
_LOG_KEYS = {"rounds": list, "seconds": float, "points": int, "dropped": int,
             "converged": bool, "solver_status": str, "settings": dict}
# tables a log holds when training asked the verifier or trained several seeds
_LOG_TABLES = {"verifier": (list, type(None)), "candidates": (list, type(None))}
_ROUND_KEYS = {"round": int, "points": int, "iterations": int, "seconds": float, "loss": float,
               "fraction_satisfied": float, "status": str, "check_points": int,
               "violations": int, "worst_check_rate": float, "added": int}
_VERIFIER_KEYS = {"round": int, "proved": bool, "verified_beta": float,
                  "falsified_worst": float, "boxes": int, "added": int, "seconds": float}
_CANDIDATE_KEYS = {"seed": int, "rounds": int, "converged": bool, "falsified_nominal": float,
                   "falsified_robust": float, "seconds": float}
_SETTINGS_KEYS = ("epsilon", "beta_margin", "x_count", "u_count", "r_count")


def read_training_log(path: Path) -> dict:
    """The training log saved with a pair, checked field by field.

    Parameters
    ----------
    path : Path
        The ``training_log.json``.

    Returns
    -------
    dict
        The log.

    Raises
    ------
    CacheError
        If the file is unreadable or lacks, or has of another type, anything
        the report reads (its rounds, verifier and candidate tables, settings).
    """
    log = storage.read_json(path)
    storage.check_fields(log, _LOG_KEYS, str(path), optional=_LOG_TABLES)
    for name, fields, optional in (("rounds", _ROUND_KEYS, None),
                                   ("verifier", _VERIFIER_KEYS, None),
                                   ("candidates", _CANDIDATE_KEYS, {"proved": bool})):
        for i, row in enumerate(log.get(name) or []):
            storage.check_fields(row, fields, f"{path}: {name}[{i}]", optional)
    if not log["rounds"] or any(k not in log["settings"] for k in _SETTINGS_KEYS):
        raise CacheError(f"{path}: no rounds, or settings lack the keys {list(_SETTINGS_KEYS)}")
    return log


def load_pair(folder: Path, key: str, network: MetricNetwork):
    """``(weights, training log)`` saved in ``folder`` for ``key``.

    Parameters
    ----------
    folder : Path
        A report folder.
    key : str
        This run's design key (``run.design_key``).
    network : MetricNetwork
        The network the weights must fit.

    Returns
    -------
    tuple
        ``(weights, training log)``.

    Raises
    ------
    ForeignPair
        For a readable pair of another key.
    CacheError
        For anything unreadable, of the wrong size, not finite or not matching
        the SHA-256 stored with its key.
    """
    path = folder / "weights.npz"
    z = storage.read_npz(path, {"weights": "f", "key": "U"})
    saved = str(z["key"])
    if saved != key:
        raise ForeignPair(
            f"{path} holds a metric trained for another problem or design (its key "
            f"{saved} ≠ this design's key {key}); rerun with --retrain to replace it")
    weights = z["weights"]
    if weights.shape != (network.n_weights,):
        raise CacheError(f"{path} holds {weights.size} weights (shape {weights.shape}) but the "
                         f"network {network.sizes} has {network.n_weights}")
    if not np.all(np.isfinite(weights)):
        raise CacheError(f"{path} holds non-finite weights")
    if "weights_sha256" in z:  # pairs saved before the hash existed have none
        if str(z["weights_sha256"]) != storage.weights_digest(weights, key):
            raise CacheError(f"{path}: the weights do not match the SHA-256 stored with their "
                             "key (edited or corrupt)")
    return weights, read_training_log(folder / "training_log.json")


def cache_sources(out: Path, shipped=()):
    """``out``, the finished report folders beside it, then the ``shipped`` folders.

    Hidden or temporary folders beside ``out`` are never sources. ``shipped``
    are read-only folders installed with the package for a bundled scenario
    (:func:`~ccm_casadi.scenario.shipped_reports`); nothing is written to them.

    Parameters
    ----------
    out : Path
        The run's output folder.
    shipped : iterable of Path
        Read-only folders shipped with the package.

    Yields
    ------
    Path
        Each folder once, in that order.
    """
    yield out
    seen = {os.path.abspath(out)}
    try:
        siblings = sorted(out.parent.iterdir())
    except OSError:
        siblings = []
    for d in siblings:
        if (d == out or d.name.startswith(".") or d.is_symlink() or not d.is_dir()
                or not (d / "weights.npz").is_file()):
            continue
        if storage.is_report_folder(d):
            seen.add(os.path.abspath(d))
            yield d
    for d in shipped:
        if os.path.abspath(d) not in seen and (Path(d) / "weights.npz").is_file():
            seen.add(os.path.abspath(d))
            yield Path(d)


def find_pair(out: Path, key: str, network: MetricNetwork, warn, shipped=()):
    """``(folder, weights, training log)`` of the saved pair to reuse, or ``(None,) * 3``.

    ``out`` itself, a finished report folder beside it or a ``shipped`` folder
    whose pair has this key; an unreadable pair is skipped with a warning; a
    pair of another key in ``out`` is refused (:class:`CacheError`) if nothing
    else matches.

    Parameters
    ----------
    out : Path
        The run's output folder.
    key : str
        This run's design key.
    network : MetricNetwork
        The network the weights must fit.
    warn : callable
        Called with one line per pair skipped.
    shipped : iterable of Path
        Read-only folders shipped with the package (:func:`cache_sources`).

    Returns
    -------
    tuple
        ``(folder, weights, training log)``, or ``(None, None, None)``.

    Raises
    ------
    ForeignPair
        If ``out`` holds a pair of another key and no source matches.
    """
    foreign = None
    for folder in cache_sources(out, shipped):
        if not os.path.lexists(folder / "weights.npz"):
            continue
        try:
            weights, log = load_pair(folder, key, network)
        except ForeignPair as exc:
            if folder == out:
                foreign = exc
            continue
        except CacheError as exc:
            warn(f"{exc}; not reused")
            continue
        return folder, weights, log
    if foreign is not None:
        raise foreign
    return None, None, None


#: Entries (and their dtype kinds) every training checkpoint holds.
_CHECKPOINT_ENTRIES = {"key": "U", "weights_sha256": "U", "state.weights": "f"}


def checkpoint_path(out: Path) -> Path:
    """Where the training checkpoint of a run into ``out`` is kept (beside it, hidden).

    Parameters
    ----------
    out : Path
        The run's output folder.

    Returns
    -------
    Path
        ``.NAME.checkpoint.npz`` in ``out``'s parent.
    """
    return out.parent / f".{out.name}.checkpoint.npz"


def write_checkpoint(path: Path, key: str, state: dict) -> None:
    """Save the training state atomically with the key and the weights' SHA-256.

    Parameters
    ----------
    path : Path
        The checkpoint file (:func:`checkpoint_path`).
    key : str
        The design key the state is for.
    state : dict
        The training state (``weights`` and what :func:`~ccm_casadi.training.train`
        resumes from); arrays are saved as arrays, the rest as JSON.
    """
    weights = np.asarray(state["weights"], dtype=float)
    arrays = {"key": np.array(key), "format": np.array(1),
              "weights_sha256": np.array(storage.weights_digest(weights, key))}
    for name, value in state.items():
        a = None if isinstance(value, (dict, list, tuple)) or value is None else np.asarray(value)
        if a is None or a.dtype == object:
            arrays[f"json.{name}"] = np.array(storage.json_text(value))
        else:
            arrays[f"state.{name}"] = a
    storage.write_npz(path, **arrays)


def read_checkpoint(path: Path, key: str):
    """The training state saved in ``path`` for ``key``.

    Parameters
    ----------
    path : Path
        The checkpoint file.
    key : str
        This run's design key.

    Returns
    -------
    dict or None
        The state, or None for a checkpoint of another key.

    Raises
    ------
    CacheError
        If the file is unreadable, an entry is not JSON, or the weights are
        not a finite vector matching the SHA-256 stored with them.
    """
    z = storage.read_npz(path, _CHECKPOINT_ENTRIES)
    if str(z["key"]) != key:
        return None
    state = {}
    for name, a in z.items():
        if name.startswith("state."):
            state[name[6:]] = a.item() if a.ndim == 0 else a
        elif name.startswith("json."):
            try:
                state[name[5:]] = json.loads(str(a))
            except ValueError as exc:
                raise CacheError(f"{path}: entry {name!r} is not JSON ({exc})") from exc
    w = state["weights"]
    if w.ndim != 1 or not np.all(np.isfinite(w)):
        raise CacheError(f"{path} holds weights of shape {w.shape} or non-finite ones")
    if str(z["weights_sha256"]) != storage.weights_digest(w, key):
        raise CacheError(f"{path}: the weights do not match the SHA-256 stored with them")
    return state


def check_state_format(path: Path, state) -> None:
    """Refuse a saved state of another format than :func:`~ccm_casadi.training.train` reads.

    Parameters
    ----------
    path : Path
        The checkpoint file, for the message.
    state : dict or None
        The state read from it (None passes).

    Raises
    ------
    CacheError
        If the state's ``format`` is not the training's ``STATE_FORMAT``.
    """
    from . import training
    expected = getattr(training, "STATE_FORMAT", None)
    if state is None or expected is None or "format" not in state:
        return
    if int(np.asarray(state["format"])) != expected:
        raise CacheError(f"{path} holds a training state of format {state['format']}, "
                         f"expected {expected}")


def check_checkpoint_owner(out: Path) -> None:
    """Refuse a file at the checkpoint's path that is not a checkpoint this package wrote.

    The checkpoint beside the output folder is read to resume, replaced while
    training and removed once the report is in place; a file there that is not
    a readable checkpoint (its key, its weights and their SHA-256) may be the
    user's, so the run stops before any work instead of replacing it.

    Parameters
    ----------
    out : Path
        The run's output folder.

    Raises
    ------
    OutputError
        If the file there is not a regular file or not a readable checkpoint.
    """
    ck = checkpoint_path(out)
    if not os.path.lexists(ck):
        return
    reason = "it is not a regular file" if ck.is_symlink() or not ck.is_file() else None
    if reason is None:
        try:
            storage.read_npz(ck, _CHECKPOINT_ENTRIES)
        except CacheError as exc:
            reason = " ".join(str(exc).split())
    if reason is not None:
        raise storage.OutputError(
            f"--out {out}: {ck} beside it is not a training checkpoint of ccm_casadi "
            f"({reason}); refusing to replace or remove it: move it away to run")


VERIFICATION_FORMAT = 1


def verification_key(metric, model, settings) -> str:
    """Hash of everything a continuous certificate depends on (metric, plant, budgets).

    Parameters
    ----------
    metric : casadi.Function
        The pair ``(x, r) -> (M, K)``.
    model : Model
        The plant (its source hash and boxes).
    settings : VerificationSettings
        The verifier's settings and budgets.

    Returns
    -------
    str
        Hex SHA-256, with the format and the verifier's version.
    """
    blob = json.dumps({"metric": hashlib.sha256(metric.serialize().encode()).hexdigest(),
                       "plant": model.source_hash, "settings": asdict(settings),
                       "boxes": [model.state_box.tolist(), model.input_box.tolist(),
                                 model.parameter_box.tolist()],
                       "format": VERIFICATION_FORMAT,
                       "verifier": VERIFIER_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def saved_verifications(folders, warn) -> dict:
    """Entries of ``verification.json`` in the given report folders (unreadable: skipped).

    A file of another format, or an entry that is not what the report needs
    (:func:`check_entry`: its fields and their types, each domain's sound bound
    at most its sampled worst rate, and the SHA-256 sealed with it), is skipped
    with one warning and verified again. Each file is read once.

    Parameters
    ----------
    folders : iterable of Path or None
        Report folders (None entries are skipped).
    warn : callable
        Called with one line per file or entry skipped.

    Returns
    -------
    dict
        ``{verification key: entry}`` (entries without their seal).
    """
    entries, seen = {}, set()
    for folder in folders:
        path = None if folder is None else Path(os.path.abspath(folder)) / "verification.json"
        if path is None or path in seen or not path.is_file():
            continue
        seen.add(path)
        try:
            data = storage.read_json(path)
            if data.get("format") != VERIFICATION_FORMAT:
                raise CacheError(f"{path} has format {data.get('format')!r}, not "
                                 f"{VERIFICATION_FORMAT}")
            storage.check_fields(data, {"entries": dict}, str(path))
        except CacheError as exc:
            warn(f"{exc}; not reused")
            continue
        for key, block in data["entries"].items():
            try:
                entries[key] = check_entry(block, f"{path}: entry {key[:16]}…")
            except CacheError as exc:
                warn(f"{exc}; not reused")
    return entries


# what the report reads from a saved verification entry and from each of its domains
_ENTRY_KEYS = {"verified_beta": float, "falsified_worst": float,
               "verified_beta_relaxed": float, "falsified_worst_relaxed": float,
               "nominal": dict, "robust": (dict, type(None)), "falsified_point": dict,
               "boxes": int, "consistent": bool}
_DOMAIN_KEYS = {"verified_beta": float, "falsified_worst": float, "gap": float, "boxes": int,
                "seconds": float, "stopped": str, "proved": (bool, type(None))}


def entry_digest(block: dict) -> str:
    """SHA-256 of an entry's canonical JSON text (its own ``sha256`` left out).

    Parameters
    ----------
    block : dict
        A verification entry.

    Returns
    -------
    str
    """
    text = storage.json_text({k: v for k, v in block.items() if k != "sha256"}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def sealed(entries: dict) -> dict:
    """The entries with the SHA-256 of each (checked when they are read again).

    Parameters
    ----------
    entries : dict
        ``{verification key: entry}``.

    Returns
    -------
    dict
        The same entries, each with its ``sha256``.
    """
    return {key: dict(block, sha256=entry_digest(block)) for key, block in entries.items()}


def check_entry(block, where: str) -> dict:
    """A saved verification entry without its seal, if it is sound to reuse.

    Parameters
    ----------
    block : object
        The entry as read.
    where : str
        Its file and key, for the message.

    Returns
    -------
    dict
        The entry without ``sha256``.

    Raises
    ------
    CacheError
        If a field the report reads is missing or of another type, the seal
        does not match, the top-level rates differ from the domains', or a
        domain's bound is above the worst rate found there (or NaN).
    """
    storage.check_fields(block, _ENTRY_KEYS, where)
    if "sha256" in block and block["sha256"] != entry_digest(block):
        raise CacheError(f"{where} does not match the SHA-256 sealed with it (edited or corrupt)")
    pairs = [("nominal", "verified_beta", "falsified_worst")]
    if block["robust"] is not None:
        pairs.append(("robust", "verified_beta_relaxed", "falsified_worst_relaxed"))
    for name, bound, worst in pairs:
        d = block[name]
        storage.check_fields(d, _DOMAIN_KEYS, f"{where}: {name}")
        if d["verified_beta"] != block[bound] or d["falsified_worst"] != block[worst]:
            raise CacheError(f"{where}: {bound!r} or {worst!r} differs from its {name} domain's")
        if not d["verified_beta"] <= d["falsified_worst"]:  # NaN fails too
            raise CacheError(f"{where}: the {name} bound {d['verified_beta']} is above the "
                             f"worst rate found there, {d['falsified_worst']}: not a sound bound")
    return {k: v for k, v in block.items() if k != "sha256"}
