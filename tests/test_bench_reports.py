"""The committed benchmark reports are what the committed benchmark code writes.

``bench_seeds.py`` keeps every figure of its study in ``seed_study*.json``;
rendering that file again must give the committed ``seed_study*.md`` to the
byte, and its findings must be the sentences the code derives from its
numbers, so neither the template nor the code can drift from a committed table.
"""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STUDIES = sorted((ROOT / "reports" / "benchmarks").glob("*/seed_study*.json"))


@pytest.fixture(scope="module")
def bench_seeds():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_seeds
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return bench_seeds


def test_there_are_committed_seed_studies():
    assert STUDIES, "no reports/benchmarks/*/seed_study*.json"


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_seed_study_markdown_is_its_json_rendered(bench_seeds, path):
    doc = json.loads(path.read_text())
    assert bench_seeds.markdown(doc) == path.with_suffix(".md").read_text()


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_seed_study_findings_follow_from_its_numbers(bench_seeds, path):
    doc = json.loads(path.read_text())
    assert bench_seeds.findings(doc) == doc["findings"]


def test_a_changed_figure_changes_the_markdown_and_the_findings(bench_seeds):
    doc = json.loads(STUDIES[0].read_text())
    seed = next(r for r in doc["seeds"] if "falsified" in r)
    text = bench_seeds.markdown(doc)
    seed["falsified"]["nominal"]["worst"] -= 0.01
    assert bench_seeds.markdown(doc) != text
    doc["seeds"] = [dict(r, falsified=dict(r["falsified"], nominal=dict(
        r["falsified"]["nominal"], worst=0.0))) if "falsified" in r else r for r in doc["seeds"]]
    assert any("below" in s for s in bench_seeds.findings(doc))
