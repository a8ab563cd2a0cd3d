"""The "From Python" example (tests/from_python_example.py, for the README) runs as written."""

import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "tests" / "from_python_example.py"


def test_the_example_is_short():
    assert len(EXAMPLE.read_text().splitlines()) <= 20


def test_the_example_runs_and_tracks(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # the example's paths are relative to the repository root
    namespace = runpy.run_path(str(EXAMPLE), run_name="__main__")
    out = capsys.readouterr().out
    assert out.startswith("final error")
    result = namespace["result"]
    assert result.u.shape == (30, 1) and result.estimator_on
    assert namespace["error"] < 1e-2
    assert abs(result.estimate[-1] - [1.25, 1.375]).max() < 1e-6
    assert sum(result.faults.values()) == 0
