"""Several candidate seeds: each trained, the falsifier's best kept, the choice reported."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ccm_casadi.errors import ScenarioError
from ccm_casadi.run import run_scenario
from ccm_casadi.scenario import load_scenario
from ccm_casadi.seeds import choose

ROOT = Path(__file__).resolve().parent.parent
TINY = (Path(__file__).resolve().parent / "test_run.py").read_text().split('TINY = """')[1]
TINY = TINY.split('"""')[0].replace("{{", "{").replace("}}", "}")


def _scenario(tmp_path, design: str):
    shutil.copy(ROOT / "problems" / "cstr.py", tmp_path / "cstr.py")
    text = TINY.replace("{beta}", "0.1").replace("seed = 3", design)
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return path


def test_choice_is_the_best_falsified_rate_then_robust_then_seed():
    c = [{"seed": 2, "falsified_nominal": 0.3, "falsified_robust": 0.1},
         {"seed": 0, "falsified_nominal": 0.3, "falsified_robust": 0.2},
         {"seed": 1, "falsified_nominal": float("nan"), "falsified_robust": 0.9},
         {"seed": 5, "falsified_nominal": 0.3, "falsified_robust": 0.2}]
    assert choose(c)["seed"] == 0
    assert choose(c[:1] + c[2:3])["seed"] == 2



def test_a_candidate_the_verifier_proved_is_kept_before_a_better_falsified_one():
    def cand(seed, nominal, proved=None):
        log = {} if proved is None else {"verifier": [{"proved": False}, {"proved": proved}]}
        return {"seed": seed, "falsified_nominal": nominal, "falsified_robust": 0.1, "log": log}

    assert choose([cand(0, 0.30, proved=False), cand(1, 0.27, proved=True)])["seed"] == 1
    assert choose([cand(0, 0.30), cand(1, 0.27, proved=False)])["seed"] == 0   # none proved
    assert choose([cand(0, 0.27, proved=True), cand(1, 0.30, proved=True)])["seed"] == 1


def test_seeds_are_validated(tmp_path):
    with pytest.raises(ScenarioError, match="distinct non-negative"):
        load_scenario(_scenario(tmp_path, "seeds = [1, 1]"))
    with pytest.raises(ScenarioError, match="without design.seed"):
        load_scenario(_scenario(tmp_path, "seed = 3\nseeds = [1, 2]"))


def test_run_trains_every_seed_and_keeps_the_best(tmp_path):
    path = _scenario(tmp_path, "seeds = [3, 4]")
    lines = []
    summary = run_scenario(load_scenario(path), tmp_path / "out", export_c=False, benchmark=False,
                           common_metric=False, verify=False, progress=lines.append,
                           workers=0)
    log = json.loads((tmp_path / "out" / "training_log.json").read_text())
    rates = {c["seed"]: c["falsified_nominal"] for c in log["candidates"]}
    assert sorted(rates) == [3, 4]
    assert log["seed"] == max(rates, key=lambda s: (rates[s], -s))
    assert any("kept seed" in line for line in lines)
    assert "candidate pairs" in (tmp_path / "out" / "report.md").read_text()
    # the kept pair is the one saved, and a second run reuses it (seeds are in the key)
    weights = np.load(tmp_path / "out" / "weights.npz")["weights"]
    again = run_scenario(load_scenario(path), tmp_path / "out", export_c=False,
                         benchmark=False, common_metric=False, verify=False,
                         progress=lines.append, workers=0)
    assert np.array_equal(np.load(tmp_path / "out" / "weights.npz")["weights"], weights)
    assert summary["training"]["reused"] is False and again["training"]["reused"] is True


def test_seeds_train_on_a_dask_worker_with_the_same_result(tmp_path):
    """One local worker: the same candidates, rates and choice as in this process."""
    here, there = tmp_path / "here", tmp_path / "there"
    for folder, workers in ((here, 0), (there, 1)):
        folder.mkdir()
        path = _scenario(folder, "seeds = [3, 4]")
        run_scenario(load_scenario(path), folder / "out", export_c=False, benchmark=False,
                     common_metric=False, verify=False, progress=None, workers=workers)
    a, b = (json.loads((f / "out" / "training_log.json").read_text()) for f in (here, there))
    assert a["seed"] == b["seed"]
    assert [c["falsified_nominal"] for c in a["candidates"]] == [
        c["falsified_nominal"] for c in b["candidates"]]
