"""Tests of ccm_casadi.run_cache: what a run reuses from a report folder is checked first,
the training log and each saved verification entry (found by a review: wrong-typed values
crashed the report, and an edited ``verified_beta`` of 5.0 was reported as proved)."""

import json
import math
from pathlib import Path

import pytest

from ccm_casadi import run_cache
from ccm_casadi.errors import CacheError

ROOT = Path(__file__).resolve().parent.parent
REPORT = ROOT / "reports" / "paper_example"


def _log() -> dict:
    return json.loads((REPORT / "training_log.json").read_text())


def _verification() -> dict:
    return json.loads((REPORT / "verification.json").read_text())


def _pair_key(data) -> str:
    """The key of the committed pair's entry (the one with a proved nominal rate)."""
    return max(data["entries"], key=lambda k: data["entries"][k]["verified_beta"])


def _saved(folder: Path, data, folders: int = 1):
    (folder / "verification.json").write_text(json.dumps(data))
    warnings = []
    return run_cache.saved_verifications([folder] * folders, warnings.append), warnings


def test_every_committed_training_log_is_read():
    logs = sorted((ROOT / "reports").glob("*/training_log.json"))
    assert logs
    for path in logs:
        assert run_cache.read_training_log(path)["rounds"]


def _set(path, value):
    def edit(log):
        *head, last = path
        table = log
        for k in head:
            table = table[k]
        table[last] = value
    return edit


@pytest.mark.parametrize("edit", [
    _set(("rounds", 0, "loss"), "abc"), _set(("rounds", 0, "iterations"), True),
    _set(("candidates",), "oops"), _set(("verifier",), "x"),
    _set(("verifier", 0, "verified_beta"), "high"), _set(("candidates", 0, "proved"), 1),
    _set(("candidates", 0, "seed"), "zero"), _set(("seconds",), None)],
    ids=["loss", "iterations", "candidates", "verifier", "verifier bound", "proved",
         "seed", "seconds"])
def test_a_training_log_with_a_value_of_the_wrong_type_is_not_reused(tmp_path, edit):
    log = _log()
    assert log["candidates"] and log["verifier"]   # the paper example has both tables
    edit(log)
    path = tmp_path / "training_log.json"
    path.write_text(json.dumps(log))
    with pytest.raises(CacheError, match=str(path)):
        run_cache.read_training_log(path)


def test_the_committed_entries_are_reused_without_a_warning(tmp_path):
    entries, warnings = _saved(tmp_path, _verification())
    assert len(entries) == 3 and warnings == []
    sealed = dict(_verification(), entries=run_cache.sealed(_verification()["entries"]))
    again, warnings = _saved(tmp_path, sealed)
    assert again == entries and warnings == []        # the seal is checked, then dropped


def _edit_pair(data, how):
    e = data["entries"][_pair_key(data)]
    if how == "above worst":
        e["verified_beta"] = e["nominal"]["verified_beta"] = 5.0
    elif how == "top only":
        e["verified_beta"] = 5.0
    elif how == "string":
        data["entries"][_pair_key(data)] = "x"
    elif how == "empty":
        data["entries"][_pair_key(data)] = {}
    elif how == "text bound":
        e["verified_beta"] = "high"
    elif how == "text gap":
        e["nominal"]["gap"] = "wide"
    elif how == "nan robust":
        e["robust"]["verified_beta"] = e["verified_beta_relaxed"] = math.nan


@pytest.mark.parametrize("how", ["above worst", "top only", "string", "empty", "text bound",
                                 "text gap", "nan robust"])
def test_an_entry_that_is_not_sound_to_reuse_is_verified_again(tmp_path, how):
    data = _verification()
    key = _pair_key(data)
    _edit_pair(data, how)
    entries, warnings = _saved(tmp_path, data)
    assert key not in entries and len(entries) == 2
    assert len(warnings) == 1 and key[:16] in warnings[0] and "not reused" in warnings[0]


def test_a_sealed_entry_edited_within_its_bounds_is_verified_again(tmp_path):
    data = _verification()
    data["entries"] = run_cache.sealed(data["entries"])
    key = _pair_key(data)
    e = data["entries"][key]
    e["verified_beta"] = e["nominal"]["verified_beta"] = e["verified_beta"] + 1e-3
    assert e["verified_beta"] < e["falsified_worst"]   # consistent: only the seal tells
    entries, warnings = _saved(tmp_path, data)
    assert key not in entries and len(warnings) == 1 and "SHA-256" in warnings[0]


@pytest.mark.parametrize("data", [{"format": "one", "entries": {}},
                                  {"format": run_cache.VERIFICATION_FORMAT, "entries": []},
                                  [1, 2]], ids=["format", "entries", "list"])
def test_a_verification_file_of_another_shape_warns_once(tmp_path, data):
    entries, warnings = _saved(tmp_path, data, folders=2)   # the same file through two folders
    assert entries == {} and len(warnings) == 1 and "not reused" in warnings[0]
