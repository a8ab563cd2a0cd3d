"""The package once installed: bundled problems, shipped pairs, output under the working directory.

The wheel itself is built and run from another directory by ``.ci/run``; these
tests check the parts that do not need an installation.
"""

import fnmatch
import json
import os
import shutil
import sys
from pathlib import Path

import pytest

from ccm_casadi import run as run_module
from ccm_casadi import run_cache
from ccm_casadi.errors import ScenarioError
from ccm_casadi.scenario import (
    bundled_problems,
    bundled_scenarios,
    resolve_scenario,
    shipped_reports,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent


def test_bundled_problems_are_the_problems_package():
    folder = bundled_problems()
    assert folder is not None and (folder / "__init__.py").is_file()
    assert folder.resolve() == (ROOT / "problems").resolve()
    names = bundled_scenarios()
    assert {"paper_example", "paper_example_noisy", "chemostat", "fermenter"} <= set(names)
    assert names == sorted(p.stem for p in (ROOT / "problems").glob("*.toml"))


def test_a_name_is_found_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_scenario("paper_example") == bundled_problems() / "paper_example.toml"
    # a problems/ folder in the working directory comes first
    (tmp_path / "problems").mkdir()
    (tmp_path / "problems" / "paper_example.toml").write_text("model = 'mine'\n")
    assert resolve_scenario("paper_example") == tmp_path / "problems" / "paper_example.toml"
    # a user's own file is taken as given
    own = tmp_path / "elsewhere" / "mine.toml"
    assert resolve_scenario(str(own)) == own
    with pytest.raises(ScenarioError, match="no scenario named 'nothing_here'.*paper_example"):
        resolve_scenario("nothing_here")
    with pytest.raises(ScenarioError, match="no scenario named"):
        resolve_scenario("../problems/paper_example")   # a name, not a path: refused


def test_shipped_reports_only_for_bundled_scenarios(tmp_path):
    bundled = bundled_problems() / "paper_example.toml"
    folders = shipped_reports(bundled)
    assert folders and all((f / "weights.npz").is_file() for f in folders)
    assert all((f / "training_log.json").is_file() and (f / "verification.json").is_file()
               for f in folders)
    # a copy of the same file elsewhere is a user's scenario: no shipped cache
    copy = tmp_path / "paper_example.toml"
    shutil.copy(bundled, copy)
    assert shipped_reports(copy) == []
    assert shipped_reports(tmp_path / "missing.toml") == []


def test_the_shipped_verification_is_readable():
    folders = shipped_reports(bundled_problems() / "paper_example.toml")
    warnings = []
    entries = run_cache.saved_verifications(folders, warnings.append)
    assert entries and warnings == []


def _pyproject():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_the_wheel_holds_the_problems_and_their_shipped_pairs():
    st = _pyproject()["tool"]["setuptools"]
    assert {"ccm_casadi", "problems", "problems.reports"} <= set(st["packages"])
    # every package of ccm_casadi is listed (setuptools does not discover them here)
    for init in (ROOT / "ccm_casadi").rglob("__init__.py"):
        name = ".".join(init.parent.relative_to(ROOT).parts)
        assert name in st["packages"], name
    data = st["package-data"]
    for toml in (ROOT / "problems").glob("*.toml"):
        assert any(fnmatch.fnmatch(toml.name, g) for g in data["problems"]), toml
    reports = ROOT / st["package-dir"]["problems.reports"]
    assert reports == ROOT / "reports"
    for name in bundled_scenarios():
        if not (reports / name / "weights.npz").is_file():
            continue
        for f in ("weights.npz", "training_log.json", "verification.json"):
            assert any(fnmatch.fnmatch(f"{name}/{f}", g) for g in data["problems.reports"]), f
    # the codegen templates are package data too
    assert (ROOT / "ccm_casadi" / "codegen").is_dir()


def test_a_bundled_scenario_run_from_another_directory_writes_under_it(tmp_path, monkeypatch):
    """``python -m ccm_casadi.run paper_example`` elsewhere: reports/ there, the shipped pair."""
    shipped = shipped_reports(bundled_problems() / "paper_example.toml")
    before = {f: sorted(os.listdir(f)) for f in shipped}
    stamps = {f: (f / "weights.npz").stat().st_mtime_ns for f in shipped}
    monkeypatch.chdir(tmp_path)
    lines = []
    monkeypatch.setattr("builtins.print", lambda *a, **k: lines.append(" ".join(map(str, a))))
    status = run_module.main(["paper_example", "--no-verify", "--no-c", "--no-common"])
    monkeypatch.undo()
    assert status == 0, lines
    out = tmp_path / "reports" / "paper_example"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["training"]["reused"] is True            # no training happened
    assert any("reusing the trained metric saved in" in line and
               str(shipped[0]) in line for line in lines)
    assert (out / "weights.npz").is_file() and (out / "report.md").is_file()
    # nothing was written into the shipped folders
    assert {f: sorted(os.listdir(f)) for f in shipped} == before
    assert {f: (f / "weights.npz").stat().st_mtime_ns for f in shipped} == stamps
