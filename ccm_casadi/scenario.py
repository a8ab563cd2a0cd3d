"""Scenario files: TOML data describing a plant, its true parameter and a run.

A scenario names a model file (``model = "cstr"`` is ``cstr.py`` beside the
scenario), the true parameter of the simulated plant, the estimator, the
simulation with its setpoints, and the design of the metric. Every key is
checked: an unknown, missing or mistyped key, a non-finite number, a
parameter outside its box or a state outside the state box raises
:class:`~ccm_casadi.errors.ScenarioError` naming the file and the key.
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ModelError, ScenarioError
from .model import Model, load_model

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["Setpoint", "Scenario", "load_scenario", "parse_scenario", "resolve_scenario",
           "bundled_problems", "bundled_scenarios", "shipped_reports"]

_ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Setpoint:
    """A desired state from a step on.

    Attributes
    ----------
    step : int
        First step at which the setpoint applies.
    x : tuple of float
        The desired state.
    """

    step: int
    x: tuple


@dataclass(frozen=True)
class Scenario:
    """A validated scenario.

    Attributes
    ----------
    name : str
        Stem of the scenario file.
    path : Path
        The scenario file.
    model_path : Path
        The model file.
    model : Model
        The loaded plant.
    true_parameter : ndarray
        ``r`` of the simulated plant.
    initial_estimate : ndarray
        ``r̂`` before the estimator runs.
    estimator_start : int
        First step at which the moving-horizon estimator runs (``None``
        switches it off).
    horizon : int
        Estimation horizon ``N``.
    prior_weight : float
        Weight of the last estimate in the estimator's cost.
    estimator_method : str
        ``"prediction_error"`` (the paper's form) or ``"output_error"``.
    arrival_cost : bool
        Whether the estimator keeps an arrival cost of the data that left its
        window (output-error form only).
    steps : int
        Number of simulated steps.
    x0 : ndarray
        Initial state of the plant.
    setpoints : list of Setpoint
        Setpoints sorted by step; the first is at step 0.
    reference_weights : ndarray
        Weight of each state in the reference generator (0: the state follows).
    beta : float
        Designed contraction rate ``β``.
    beta_relaxed : float
        Robust rate ``β_ℓ`` of Proposition 1.
    hidden_layers : list of int
        Hidden layer widths of the metric network.
    seed : int
        Seed of the weight initialisation and of any noise.
    seeds : list of int
        Candidate training seeds (``[design] seeds``): the run trains each and
        keeps the pair the falsifier ranks best (:mod:`ccm_casadi.seeds`);
        empty: train ``seed`` alone.
    training : dict
        Training settings overriding the defaults (see ``[training]``).
    verification : dict
        Budgets of the continuous certificate overriding the defaults (see
        ``[verification]`` and :class:`~ccm_casadi.continuous_certificate.VerificationSettings`).
    m_floor : float
        Smallest eigenvalue of the metric, ``M = m I + L Lᵀ`` (``[design] m_floor``).
    report_notes : list of str
        Paragraphs the scenario's author adds to the report (``[report] notes``);
        everything else in the report is computed from the run.
    paper_steps : int
        Steps shown as the paper's figure (its 1.0 h).
    noise_std : ndarray
        Standard deviation of the measurement noise per state (zeros: none).
    noise_seed : int
        Seed of the measurement noise.
    noise_realisations : int
        Number of further noise realisations (seeds ``noise_seed + 1 …``) the
        run repeats the estimator-on loop with, to measure the spread of the
        estimate (0: none).
    """

    name: str
    path: Path
    model_path: Path
    model: Model
    true_parameter: np.ndarray
    initial_estimate: np.ndarray
    estimator_start: int | None
    horizon: int
    prior_weight: float
    steps: int
    x0: np.ndarray
    setpoints: list
    reference_weights: np.ndarray
    beta: float
    beta_relaxed: float
    hidden_layers: list
    seed: int
    seeds: list = field(default_factory=list)
    training: dict = field(default_factory=dict)
    verification: dict = field(default_factory=dict)
    m_floor: float = 0.05
    report_notes: list = field(default_factory=list)
    paper_steps: int = 10
    noise_std: np.ndarray = None
    noise_seed: int = 0
    noise_realisations: int = 0
    estimator_method: str = "prediction_error"
    arrival_cost: bool = False

    def setpoint_at(self, k: int) -> np.ndarray:
        """The setpoint in force at step ``k``.

        Parameters
        ----------
        k : int
            Step index.

        Returns
        -------
        ndarray
        """
        current = self.setpoints[0].x
        for sp in self.setpoints:
            if sp.step <= k:
                current = sp.x
        return np.asarray(current, dtype=float)

    def with_estimator_off(self) -> "Scenario":
        """The same scenario with the estimator switched off (for contrast)."""
        from dataclasses import replace
        return replace(self, estimator_start=None)


# key -> (type, required); a section maps to a dict of such entries
_SCHEMA = {
    "model": (str, True),
    "plant": {"parameter": ("vector", True)},
    "estimator": {"initial_estimate": ("vector", True), "start_step": ("int_or_false", True),
                  "horizon": (int, True), "prior_weight": (float, False),
                  "method": (str, False), "arrival_cost": (bool, False)},
    "simulation": {"steps": (int, True), "x0": ("vector", True),
                   "setpoints": ("setpoints", True), "paper_steps": (int, False)},
    "design": {"beta": (float, True), "beta_relaxed": (float, True),
               "hidden_layers": ("int_list", True), "seed": (int, False),
               "seeds": ("seed_list", False), "m_floor": (float, False)},
    "reference": {"weights": ("vector", False)},
    "noise": {"measurement_std": ("vector", True), "seed": (int, False),
              "realisations": (int, False)},
    "training": {"x_count": (int, False), "u_count": (int, False), "r_count": (int, False),
                 "rounds": (int, False), "max_iter": (int, False), "epsilon": (float, False),
                 "robust_r_count": (int, False), "robust_x_count": (int, False),
                 "robust_check_x_count": (int, False),
                 "check_points": (int, False), "add_per_round": (int, False),
                 "certify_factor": (int, False), "beta_margin": (float, False),
                 "diagonal_floor": (float, False), "diagonal_weight": (float, False),
                 "weight_decay": (float, False), "verifier_boxes": (int, False),
                 "screen_check": (bool, False)},
    "verification": {"tol": (float, False), "max_boxes": (int, False),
                     "robust_max_boxes": (int, False), "falsifier_starts": (int, False),
                     "robust": (bool, False)},
    "report": {"notes": ("str_list", False)},
}
_OPTIONAL_SECTIONS = {"reference", "noise", "training", "verification", "report"}
#: ``[training]`` keys for which 0 is allowed (0 switches the term off).
_MAY_BE_ZERO = {"diagonal_floor", "beta_margin", "verifier_boxes", "weight_decay"}
#: Largest ``simulation.steps`` (longer runs are better split into scenarios).
MAX_STEPS = 1_000_000
#: Largest number of points any ``[training]`` grid may have (10⁷ points of a grid, each
#: with its Jacobians, take gigabytes).
MAX_GRID_POINTS = 10_000_000


def _fail(path, key, expected, got=None):
    where = f"{path}: key '{key}'"
    msg = f"{where}: expected {expected}" + ("" if got is None else f", got {got!r}")
    raise ScenarioError(msg)


def _finite(path, key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(path, key, "a number", v)
    if not math.isfinite(float(v)):
        _fail(path, key, "a finite number", v)
    return float(v)


def _check_value(path, key, kind, v):
    if kind is str:
        if not isinstance(v, str):
            _fail(path, key, "a string", v)
        return v
    if kind is bool:
        if not isinstance(v, bool):
            _fail(path, key, "true or false", v)
        return v
    if kind is int:
        if isinstance(v, bool) or not isinstance(v, int):
            _fail(path, key, "an integer", v)
        return v
    if kind is float:
        return _finite(path, key, v)
    if kind == "int_or_false":
        if v is False:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            _fail(path, key, "a non-negative integer (or false to switch off)", v)
        return v
    if kind == "vector":
        if not isinstance(v, list) or not v:
            _fail(path, key, "a non-empty list of numbers", v)
        return np.array([_finite(path, key, e) for e in v])
    if kind == "str_list":
        if not isinstance(v, list) or any(not isinstance(e, str) for e in v):
            _fail(path, key, "a list of strings", v)
        return list(v)
    if kind == "seed_list":
        if not isinstance(v, list) or not v or any(
                isinstance(e, bool) or not isinstance(e, int) or e < 0 for e in v) or len(
                set(v)) != len(v):
            _fail(path, key, "a non-empty list of distinct non-negative integers", v)
        return list(v)
    if kind == "int_list":
        if not isinstance(v, list) or not v or any(
                isinstance(e, bool) or not isinstance(e, int) or e < 1 for e in v):
            _fail(path, key, "a non-empty list of positive integers", v)
        return list(v)
    if kind == "setpoints":
        if not isinstance(v, list) or not v:
            _fail(path, key, "a non-empty list of {step = int, x = [...]} tables", v)
        out = []
        for i, sp in enumerate(v):
            k = f"{key}[{i}]"
            if not isinstance(sp, dict) or set(sp) != {"step", "x"}:
                _fail(path, k, "a table with exactly the keys 'step' and 'x'", sp)
            step = _check_value(path, f"{k}.step", int, sp["step"])
            if step < 0:
                _fail(path, f"{k}.step", "a non-negative integer", step)
            x = _check_value(path, f"{k}.x", "vector", sp["x"])
            out.append(Setpoint(step, tuple(float(e) for e in x)))
        return out
    raise AssertionError(kind)  # pragma: no cover


def _validate(path, data) -> dict:
    """Check ``data`` against the schema; return ``{dotted key: value}``."""
    if not isinstance(data, dict):
        _fail(path, "<root>", "a table")
    values = {}
    for key in data:
        if key not in _SCHEMA:
            _fail(path, key, f"one of the known keys {sorted(_SCHEMA)} (unknown key)")
    for key, spec in _SCHEMA.items():
        if isinstance(spec, tuple):
            kind, required = spec
            if key not in data:
                if required:
                    _fail(path, key, "a value (missing key)")
                continue
            values[key] = _check_value(path, key, kind, data[key])
            continue
        section = data.get(key)
        if section is None:
            if key in _OPTIONAL_SECTIONS:
                continue
            _fail(path, key, "a table (missing section)")
        if not isinstance(section, dict):
            _fail(path, key, "a table", section)
        for sub in section:
            if sub not in spec:
                _fail(path, f"{key}.{sub}", f"one of {sorted(spec)} (unknown key)")
        for sub, (kind, required) in spec.items():
            dotted = f"{key}.{sub}"
            if sub not in section:
                if required:
                    _fail(path, dotted, "a value (missing key)")
                continue
            values[dotted] = _check_value(path, dotted, kind, section[sub])
    return values


def _check_box(path, key, v, box, what):
    if v.shape != (box.shape[0],):
        _fail(path, key, f"{box.shape[0]} numbers ({what} dimension)", v.tolist())
    if np.any(v < box[:, 0]) or np.any(v > box[:, 1]):
        _fail(path, key, f"a point inside the {what} box {box.tolist()}", v.tolist())


def parse_scenario(data: dict, path) -> Scenario:
    """Validate parsed TOML ``data`` of the scenario file ``path``.

    Parameters
    ----------
    data : dict
        The parsed TOML document.
    path : str or Path
        The file it came from (names the scenario and locates the model).

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        On any invalid key or value; the message names the file and the key.
    """
    path = Path(path)
    v = _validate(path, data)
    model_path, model = _scenario_model(path, v["model"])
    order, setpoints = _scenario_points(path, v, model)
    c = _scenario_numbers(path, v, model)
    _check_setpoints_feasible(path, v, model, order, setpoints, c["weights"])
    c.update(_estimator_options(path, v, c["noise"]))
    return Scenario(
        name=path.stem, path=path, model_path=model_path, model=model,
        true_parameter=v["plant.parameter"], initial_estimate=v["estimator.initial_estimate"],
        estimator_start=v["estimator.start_step"], horizon=c["horizon"],
        prior_weight=c["prior"], steps=c["steps"], x0=v["simulation.x0"],
        setpoints=setpoints, reference_weights=c["weights"], beta=c["beta"],
        beta_relaxed=c["beta_l"], hidden_layers=v["design.hidden_layers"],
        seed=v.get("design.seed", 0), seeds=list(v.get("design.seeds", [])),
        training=c["training"],
        verification=c["verification"], m_floor=float(c["m_floor"]),
        report_notes=v.get("report.notes", []),
        paper_steps=v.get("simulation.paper_steps", min(10, c["steps"])),
        noise_std=c["noise"], noise_seed=v.get("noise.seed", 0), estimator_method=c["method"],
        arrival_cost=c["arrival"], noise_realisations=c["realisations"])


def _scenario_model(path, name):
    """``(model file, model)`` named by the key ``model``: a plain file name beside the scenario."""
    if (not name or name in (".", "..") or ".." in name or name.startswith(".")
            or "/" in name or "\\" in name or (os.altsep and os.altsep in name)
            or "\0" in name or Path(name).is_absolute() or Path(name).name != name):
        _fail(path, "model", "the plain name of a model file beside the scenario (no folder, "
                             "no '..', no absolute path: a scenario runs only the Python file "
                             "next to it)", name)
    model_path = (path.parent / f"{name}.py").resolve()
    if not model_path.is_file():
        _fail(path, "model", f"the name of a model file beside the scenario "
                             f"({model_path} does not exist)", name)
    try:
        model = load_model(model_path)
    except ModelError as exc:
        raise ScenarioError(f"{path}: key 'model': {exc}") from exc
    return model_path, model


def _scenario_points(path, v, model):
    """Parameters, initial state and setpoints checked against the boxes: ``(order, setpoints)``.

    ``order`` gives each sorted setpoint's position in the file.
    """
    _check_box(path, "plant.parameter", v["plant.parameter"], model.parameter_box, "parameter")
    _check_box(path, "estimator.initial_estimate", v["estimator.initial_estimate"],
               model.parameter_box, "parameter")
    _check_box(path, "simulation.x0", v["simulation.x0"], model.state_box, "state")
    raw = v["simulation.setpoints"]
    order = sorted(range(len(raw)), key=lambda i: raw[i].step)  # file positions, by step
    setpoints = [raw[i] for i in order]
    if setpoints[0].step != 0:
        _fail(path, "simulation.setpoints", "a setpoint at step 0", setpoints[0].step)
    for i, sp in zip(order, setpoints, strict=True):
        _check_box(path, f"simulation.setpoints[{i}].x", np.array(sp.x), model.state_box, "state")
    if len({sp.step for sp in setpoints}) != len(setpoints):
        _fail(path, "simulation.setpoints", "distinct steps")
    return order, setpoints


def _scenario_numbers(path, v, model) -> dict:
    """Steps, horizon, rates, weights, noise, ``[training]``, ``[verification]``, ``m_floor``."""
    steps = v["simulation.steps"]
    if not 1 <= steps <= MAX_STEPS:
        _fail(path, "simulation.steps", f"an integer from 1 to {MAX_STEPS}", steps)
    _check_steps(path, v, steps)
    horizon = v["estimator.horizon"]
    beta, beta_l = v["design.beta"], v["design.beta_relaxed"]
    if not 0 < beta < 1:
        _fail(path, "design.beta", "a number in (0, 1)", beta)
    if not 0 < beta_l <= beta:
        _fail(path, "design.beta_relaxed", f"a number in (0, beta = {beta}]", beta_l)
    weights = v.get("reference.weights", np.ones(model.n))
    if weights.shape != (model.n,) or np.any(weights < 0) or not np.any(weights > 0):
        _fail(path, "reference.weights", f"{model.n} non-negative numbers, not all zero",
              weights.tolist())
    noise = v.get("noise.measurement_std", np.zeros(model.n))
    if noise.shape != (model.n,) or np.any(noise < 0):
        _fail(path, "noise.measurement_std", f"{model.n} non-negative numbers", noise.tolist())
    training = {k.split(".", 1)[1]: val for k, val in v.items() if k.startswith("training.")}
    for k, val in training.items():
        if isinstance(val, bool):
            continue  # checked as true or false above
        if k in _MAY_BE_ZERO and val < 0:
            _fail(path, f"training.{k}", "a number ≥ 0", val)
        elif k not in _MAY_BE_ZERO and val <= 0:
            _fail(path, f"training.{k}", "a positive number", val)
    _check_grid_sizes(path, training, model)
    verification = {k.split(".", 1)[1]: val for k, val in v.items()
                    if k.startswith("verification.")}
    for k, val in verification.items():
        if not isinstance(val, bool) and val <= 0 and k != "falsifier_starts":
            _fail(path, f"verification.{k}", "a positive number", val)
    if "design.seeds" in v and "design.seed" in v:
        _fail(path, "design.seeds", "given without design.seed (the chosen seed is one of "
              "the seeds)", v["design.seeds"])
    m_floor = v.get("design.m_floor", 0.05)
    if not m_floor > 0:
        _fail(path, "design.m_floor", "a positive number", m_floor)
    return {"steps": steps, "horizon": horizon, "beta": beta, "beta_l": beta_l,
            "weights": weights, "noise": noise, "training": training,
            "verification": verification, "m_floor": m_floor}


def _check_steps(path, v, steps) -> None:
    """The horizon, the estimator's start, the paper steps and the setpoints fit ``steps``."""
    horizon = v["estimator.horizon"]
    if not 1 <= horizon <= steps:
        _fail(path, "estimator.horizon", f"an integer from 1 to simulation.steps = {steps}",
              horizon)
    start = v["estimator.start_step"]
    if start is not None and start >= steps:
        _fail(path, "estimator.start_step", f"a step below simulation.steps = {steps} (or false "
              "to switch the estimator off)", start)
    paper = v.get("simulation.paper_steps")
    if paper is not None and not 1 <= paper <= steps:
        _fail(path, "simulation.paper_steps", f"an integer from 1 to simulation.steps = {steps}",
              paper)
    for i, sp in enumerate(v["simulation.setpoints"]):
        if sp.step >= steps:
            _fail(path, f"simulation.setpoints[{i}].step",
                  f"a step below simulation.steps = {steps}", sp.step)


# the [training] grids: their counts, with the exponent of each (n, m, l: the model's sizes)
_GRIDS = {"initial grid points": (("x_count", "n"), ("u_count", "m"), ("r_count", "l")),
          "robust pairs": (("robust_x_count", "n"), ("robust_r_count", "2l")),
          "robust lattice states": (("robust_check_x_count", "n"),),
          "random check points": (("check_points", "1"),)}


def _check_grid_sizes(path, training, model) -> None:
    """Refuse ``[training]`` counts whose grids would not fit in memory (before any work).

    A count left out is taken as 1 here (its default is set from the model, small).
    """
    power = {"n": model.n, "m": model.m, "l": model.l, "2l": 2 * model.l, "1": 1}
    for grid, counts in _GRIDS.items():
        size = math.prod(training.get(k, 1) ** power[e] for k, e in counts)
        given = [k for k, _ in counts if k in training]
        if size > MAX_GRID_POINTS:
            formula = " × ".join(f"{k}^{e}" if e != "1" else k for k, e in counts)
            _fail(path, f"training.{given[0]}", f"counts giving at most {MAX_GRID_POINTS} "
                  f"{grid} ({formula} = {size:.3g} here)", training[given[0]])


def _check_setpoints_feasible(path, v, model, order, setpoints, weights) -> None:
    """ScenarioError unless each setpoint has a feasible equilibrium for both parameters."""
    from .reference import check_feasible
    for i, sp in zip(order, setpoints, strict=True):
        for label, r in (("estimator.initial_estimate", v["estimator.initial_estimate"]),
                         ("plant.parameter", v["plant.parameter"])):
            report = check_feasible(model, np.array(sp.x), r, weights=weights)
            if not report.feasible:
                _fail(path, f"simulation.setpoints[{i}].x",
                      f"a setpoint with a feasible equilibrium in the boxes for {label} = "
                      f"{r.tolist()} ({report.message})", list(sp.x))


def _estimator_options(path, v, noise) -> dict:
    """The estimator's method, arrival cost and prior weight, and the noise realisations."""
    method = v.get("estimator.method", "prediction_error")
    if method not in ("prediction_error", "output_error"):
        _fail(path, "estimator.method", "'prediction_error' or 'output_error'", method)
    realisations = v.get("noise.realisations", 0)
    if realisations < 0:
        _fail(path, "noise.realisations", "a non-negative integer", realisations)
    if realisations and not np.any(noise > 0):
        _fail(path, "noise.realisations", "0 when measurement_std is all zeros", realisations)
    arrival = v.get("estimator.arrival_cost", False)
    if arrival and method != "output_error":
        _fail(path, "estimator.arrival_cost", "false unless method = 'output_error' (the "
              "arrival cost summarises the output-error form's window)", arrival)
    prior = v.get("estimator.prior_weight", 1e-8)
    if prior < 0:
        _fail(path, "estimator.prior_weight", "a non-negative number", prior)
    return {"method": method, "realisations": realisations, "arrival": arrival,
            "prior": prior}


def load_scenario(path) -> Scenario:
    """Read and validate a scenario TOML file.

    Parameters
    ----------
    path : str or Path
        The scenario file.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        If the file is missing, is not valid TOML, or any key is invalid.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: scenario file does not exist")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from exc
    return parse_scenario(data, path)


def bundled_problems() -> Path | None:
    """The folder of the plants and scenarios shipped with the package.

    It is the ``problems`` package installed beside ``ccm_casadi`` (in a
    source checkout, the repository's ``problems/``); it is located without
    importing anything.

    Returns
    -------
    Path or None
        The folder, or None if the package is not installed.
    """
    beside = _ROOT / "problems"
    if (beside / "__init__.py").is_file():
        return beside
    try:
        spec = importlib.util.find_spec("problems")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith("__init__.py"):
        return None
    return Path(spec.origin).parent


def bundled_scenarios() -> list:
    """Names of the scenarios shipped with the package.

    Returns
    -------
    list of str
        Stems of the ``.toml`` files in :func:`bundled_problems`, sorted.
    """
    folder = bundled_problems()
    return [] if folder is None else sorted(p.stem for p in folder.glob("*.toml"))


def shipped_reports(path) -> list:
    """Read-only folders holding the pair and verification shipped for a scenario file.

    Only a scenario shipped with the package has any: ``reports/NAME/``
    inside the installed ``problems`` package (package data copied from the
    repository's ``reports/NAME/`` when the wheel is built) or, in a source
    checkout, the repository's ``reports/NAME/``. A run reads them as a
    cache (a pair and verifications are keyed, so a stale one is never used)
    and never writes into them.

    Parameters
    ----------
    path : str or Path
        The scenario file.

    Returns
    -------
    list of Path
        Existing folders, installed one first.
    """
    folder = bundled_problems()
    path = Path(path)
    if folder is None or not path.is_file():
        return []
    try:
        if path.resolve().parent != folder.resolve():
            return []
    except OSError:
        return []
    candidates = [folder / "reports" / path.stem]
    if (folder.parent / "pyproject.toml").is_file():   # a source checkout
        candidates.append(folder.parent / "reports" / path.stem)
    return [c for c in candidates if c.is_dir() and not c.is_symlink()]


def resolve_scenario(name: str) -> Path:
    """The scenario file for a name or a path.

    Parameters
    ----------
    name : str
        A path to a ``.toml`` file, or a name ``NAME`` for ``problems/NAME.toml``
        in the working directory, else for the scenario ``NAME`` shipped with
        the package (:func:`bundled_problems`).

    Returns
    -------
    Path

    Raises
    ------
    ScenarioError
        If ``name`` is neither a file nor the name of a scenario.
    """
    p = Path(name)
    if p.suffix == ".toml" or p.is_file():
        return p
    if name and p.name == name and not name.startswith("."):   # a plain name, no path
        local = Path.cwd() / "problems" / f"{name}.toml"
        if local.is_file():
            return local
        folder = bundled_problems()
        if folder is not None and (folder / f"{name}.toml").is_file():
            return folder / f"{name}.toml"
    names = ", ".join(bundled_scenarios()) or "none"
    raise ScenarioError(f"no scenario named {name!r}: neither problems/{name}.toml in the "
                        f"working directory nor a bundled scenario (bundled: {names})")
