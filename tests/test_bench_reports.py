"""The committed seed studies are what the committed ``bench_seeds.py`` writes.

``bench_seeds.py`` keeps every figure of its study in ``seed_study*.json``;
rendering that file again must give the committed ``seed_study*.md`` to the
byte, and its findings must be the sentences the code derives from its
numbers, so neither the template nor the code can drift from a committed table.
The same holds for ``bench_training.json`` and ``bench_training.md``, and
``bench_training.py``'s summary of repeated runs (paired ratios) is checked.
"""

import copy
import json
import sys
from pathlib import Path

import pytest
from toy_problems import face_problem

from ccm_casadi.network import MetricNetwork

ROOT = Path(__file__).resolve().parent.parent
STUDIES = sorted((ROOT / "reports" / "benchmarks").glob("*/seed_study*.json"))


def _benchmark(name):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        return __import__(name)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


@pytest.fixture(scope="module")
def bench_seeds():
    return _benchmark("bench_seeds")


def test_bench_training_markdown_is_its_json_rendered():
    bench_training = _benchmark("bench_training")
    path = ROOT / "reports" / "benchmarks" / "paper_example" / "bench_training.json"
    assert bench_training.markdown(_study(path)) == path.with_suffix(".md").read_text(
        encoding="utf-8")


def test_bench_training_pairs_each_repeat_with_the_fastest_peer_of_that_repeat():
    bench_training = _benchmark("bench_training")
    rows = [{"method": "ipopt", "all_seconds": [10.0, 12.0, 11.0], "same_pair": True},
            {"method": "torch-lbfgs", "all_seconds": [20.0, 10.0, 30.0], "same_pair": True},
            {"method": "torch-adam", "all_seconds": [40.0, 40.0, 22.0], "same_pair": True}]
    text = bench_training._repeat_text(rows, 3)
    assert "ipopt 10.0 / 12.0 / 11.0; torch-lbfgs 20.0 / 10.0 / 30.0" in text
    assert "ipopt over the fastest peer of the same repeat: 0.50, 1.20, 0.50." in text
    assert text.endswith("Every method gave the same weights in every run.")
    rows[0]["same_pair"] = False
    assert bench_training._repeat_text(rows, 3).endswith(
        "**The runs of ipopt gave different weights.**")
    assert bench_training._repeat_text(rows[:1], 1) == "Each method was trained once."


def _study(path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def test_there_are_committed_seed_studies():
    assert STUDIES, "no reports/benchmarks/*/seed_study*.json"


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_seed_study_markdown_is_its_json_rendered(bench_seeds, path):
    assert bench_seeds.markdown(_study(path)) == path.with_suffix(".md").read_text(
        encoding="utf-8")


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_seed_study_findings_follow_from_its_numbers(bench_seeds, path):
    doc = _study(path)
    assert bench_seeds.findings(doc) == doc["findings"]


def test_a_changed_figure_changes_the_markdown_and_the_findings(bench_seeds):
    doc = _study(STUDIES[0])
    seed = next(r for r in doc["seeds"] if "falsified" in r)
    text = bench_seeds.markdown(doc)
    seed["falsified"]["nominal"]["worst"] -= 0.01
    assert bench_seeds.markdown(doc) != text
    finished = [r["seed"] for r in doc["seeds"] if "falsified" in r]
    for r in doc["seeds"]:
        if "falsified" in r:
            r["falsified"]["nominal"]["worst"] = 0.0
    ceiling = doc["ceiling"]
    assert any(s.startswith(f"The falsified worst nominal rate is below {ceiling} for "
                            f"seed(s) {finished}:") for s in bench_seeds.findings(doc))


def test_a_study_where_no_seed_finished_leaves_its_sections_empty(bench_seeds):
    doc = copy.deepcopy(_study(STUDIES[0]))
    doc["seeds"] = [{"seed": r["seed"], "status": "timed out"} for r in doc["seeds"]]
    doc["spread"] = {k: None for k in doc["spread"]}
    doc["committed"] = {"status": "timed out"}
    doc["findings"] = bench_seeds.findings(doc)
    text = bench_seeds.markdown(doc)
    assert doc["findings"][0].startswith("Did not finish: seed ")
    assert "| 0 | timed out |" in text
    # an empty section adds no line: one blank line between a table's rule and the next heading
    assert "|---|---|---|---|---|---|---|\n\n## Findings\n\n- Did not finish: seed " in text
    assert text.endswith("(*polish*):\n\n")


def test_bench_verify_writes_levels_rounded_down_and_worst_rates_up():
    bench_verify = _benchmark("bench_verify")
    row = {"domain": "robust", "falsifier_worst": 0.2174804, "falsified_worst": 0.2174804,
           "delta": 0.005, "level": 0.2124804, "kind": "", "proved": True, "boxes": 6466032,
           "seconds": 784.4, "run_boxes": 6466032, "run_seconds": 784.4,
           "run_verified_beta": 0.2124804, "stopped": "tolerance", "boxes_per_second": 8243.0}
    info = dict(folder="paper_example", command="c", workers=2, platform="p", cores=2,
                total="1", load_start="0", load_end="0", batch=1, chunk=1, as_run="", tol=0.005,
                budget=1, versions="v")
    given = dict(row, kind="given", level=0.21, delta=0.2174804 - 0.21, boxes=5877446)
    text = bench_verify.markdown([row, given], info)
    # to nearest the level would read 0.2125, above the bound that reached it
    assert "| robust | 0.2175 | 0.005 | 0.2124 | 6466032 |" in text
    # the double nearest 0.21 lies below it: rounded down it would read 0.2099
    assert "| robust | 0.2175 | 0.0075 (*given*) | 0.21 | 5877446 |" in text
    assert "proved β ≥ 0.2124" in text and "worst rate 0.2175." in text


def test_bench_training_writes_the_robust_verdicts_and_the_time_to_the_whole_design():
    bench_training = _benchmark("bench_training")
    info = _study(ROOT / "reports" / "benchmarks" / "paper_example" / "bench_training.json")
    info["settings"]["verify_robust_boxes"] = 6500000
    proved, refuted, old = (copy.deepcopy(info["rows"][0]) for _ in range(3))
    proved.update(method="a", robust_verified_beta=0.2124804, robust_verified_seconds=700.04,
                  robust_design_proved=True, design_proved=True, to_verified_design=40.0,
                  to_verified_both=740.04)
    refuted.update(method="b", robust_verified_beta=None, robust_verified_seconds=None,
                   robust_design_proved=False, to_verified_both=None)
    for key in ("robust_verified_beta", "robust_verified_seconds", "robust_design_proved",
                "to_verified_both"):
        old.pop(key, None)   # a row written before the robust verdicts existed
    info["rows"] = [proved, refuted, dict(old, method="c")]
    text = bench_training.markdown(info)
    assert "with at most 6500000 boxes, stopped as soon as β_ℓ = 0.21 is proved" in text
    assert "| 40.0 | 0.2124 | 700.0 | 740.0 |\n" in text
    rows = {}   # the first table's rows (the time split's rows follow)
    for line in text.splitlines():
        if line.startswith("| "):
            rows.setdefault(line.split(" | ")[0], line)
    assert rows["| b"].endswith(" | refuted | — | — |")
    assert rows["| c"].endswith(" | — | — | — |")


def test_bench_training_names_the_ridge_term_of_the_loss():
    bench_training = _benchmark("bench_training")
    info = _study(ROOT / "reports" / "benchmarks" / "paper_example" / "bench_training.json")
    info["weight_decay"] = 3e-5
    assert "the scenario's weight decay λ = 3e-05." in bench_training.markdown(info)
    info.pop("weight_decay")   # a table written before the setting existed
    assert "with no ridge term on the weights." in bench_training.markdown(info)


def test_bound_gaps_are_sound_and_grow_with_the_metrics_curvature():
    bench_training = _benchmark("bench_training")
    model, _ = face_problem()
    network = MetricNetwork.for_model(model, (4,))
    flat = network.initial_weights(0)
    a, b = network.sizes[-2:]
    last = slice(flat.size - b - a * b, flat.size - b)     # the output layer's matrix
    constant, curved = flat.copy(), flat.copy()
    constant[last] = 0.0       # M = (0.05 + 1) I and K = 0 everywhere: ρ = 1 − 1.05/1.05 = 0
    curved[last] *= 40.0
    flat_gaps = bench_training.bound_gaps(model, network, constant, 40, samples=16)
    curved_gaps = bench_training.bound_gaps(model, network, curved, 40, samples=16)
    for gaps in (flat_gaps, curved_gaps):
        assert gaps["nominal"] >= 0.0 and gaps["robust"] >= 0.0   # a bound below every rate
    # a constant pair on x+ = x + u has the rate 0 everywhere: the bound is exact up to rounding
    assert flat_gaps["nominal"] < 1e-9 and flat_gaps["robust"] < 1e-9
    assert curved_gaps["nominal"] > 1e-3 and curved_gaps["robust"] > 1e-3


def test_every_committed_benchmark_output_counts_as_the_benchmarks_own():
    """The committed outputs must pass the check that keeps a user's file from being
    replaced, or the documented commands could not write them again."""
    from ccm_casadi import storage

    folder = ROOT / "reports" / "benchmarks" / "paper_example"
    checks = {"bench_training.md": {"title": "# Training benchmark"},
              "bench_training.json": {"keys": ("scenario", "settings")},
              "bench_verify.md": {"title": "# Verifier benchmark"},
              "bench_verify.json": {"keys": ("domain", "level")},
              "seed_study.md": {"title": "# Seed study"},
              "seed_study.json": {"keys": ("scenario", "seed_list")},
              "verifier_feedback.md": {"title": "# Training with the verifier's feedback"},
              "verifier_feedback.json": {"keys": ("settings", "asked")}}
    for name, kw in checks.items():
        storage.check_replaceable(folder / name, **kw)


@pytest.mark.parametrize("name, args", [
    ("bench_controller", ["{user}"]),
    ("bench_training", ["paper_example", "--out", "{folder}"]),
    ("bench_verifier_feedback", ["--out", "{folder}"]),
    ("bench_seeds", ["--scenario", "paper_example", "--seeds", "0", "--out", "{folder}"]),
    ("bench_verify", [str(ROOT / "reports" / "paper_example"), "--out", "{folder}"])])
def test_a_benchmark_never_replaces_a_users_file(tmp_path, capsys, name, args):
    """Found by a review: a user's file at a benchmark's output path was overwritten."""
    from ccm_casadi.errors import command_status

    folder = tmp_path / "out"
    folder.mkdir()
    outputs = {"bench_controller": "user.json", "bench_training": "bench_training.md",
               "bench_verifier_feedback": "verifier_feedback.md", "bench_seeds": "seed_study.md",
               "bench_verify": "bench_verify.md"}
    user = folder / outputs[name]
    user.write_text("USER DATA\n")
    argv = [a.format(user=user, folder=folder) for a in args]
    assert command_status(_benchmark(name).main, argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "refusing to replace it" in err, err
    assert user.read_text() == "USER DATA\n" and sorted(folder.iterdir()) == [user]


@pytest.mark.parametrize("content", [None, "garbage\n"], ids=["missing", "garbage"])
def test_bench_controller_refuses_a_bad_metric_in_one_line(tmp_path, capsys, content):
    """Found by a review: a missing or corrupt metric gave a CasADi traceback."""
    from ccm_casadi.errors import command_status

    metric = tmp_path / "metric.casadi"
    if content is not None:
        metric.write_text(content)
    argv = [str(tmp_path / "out.json"), "--metric", str(metric)]
    assert command_status(_benchmark("bench_controller").main, argv) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "out.json").exists()


def test_bench_controller_refuses_counts_below_one(tmp_path):
    with pytest.raises(SystemExit) as info:   # argparse: its usage and one line, status 2
        _benchmark("bench_controller").main([str(tmp_path / "out.json"), "--points", "0"])
    assert info.value.code == 2 and not (tmp_path / "out.json").exists()
