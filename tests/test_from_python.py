"""The "From Python" example runs as written: the file tests/from_python_example.py and the
README's code block of that section (the same text)."""

import re
import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "tests" / "from_python_example.py"
README = ROOT / "README.md"


def readme_example() -> str:
    """The first ```python block of the README's "From Python" section."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## From Python"):].split("\n## ")[0]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match, "the README's From Python section has no ```python block"
    return match.group(1)


def test_the_example_is_short():
    assert len(EXAMPLE.read_text().splitlines()) <= 20
    assert len(readme_example().splitlines()) <= 20


def test_the_readme_shows_the_tested_file():
    assert readme_example() == EXAMPLE.read_text(encoding="utf-8")


def _check(namespace, out):
    assert out.startswith("final error")
    result = namespace["result"]
    assert result.u.shape == (30, 1) and result.estimator_on
    assert namespace["error"] < 1e-2
    assert abs(result.estimate[-1] - [1.25, 1.375]).max() < 1e-6
    assert sum(result.faults.values()) == 0


def test_the_example_runs_and_tracks(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # the example's paths are relative to the repository root
    namespace = runpy.run_path(str(EXAMPLE), run_name="__main__")
    _check(namespace, capsys.readouterr().out)


def test_the_readme_example_runs_and_tracks(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    namespace = {"__name__": "__main__"}
    exec(compile(readme_example(), str(README), "exec"), namespace)
    _check(namespace, capsys.readouterr().out)
