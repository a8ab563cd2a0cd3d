"""Command line: ``python -m ccm_casadi.codegen SCENARIO --out DIR``."""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import casadi as ca

from .. import __version__, storage
from ..curves import GeodesicSettings
from ..errors import CacheError, CcmError, ScenarioError
from ..model import Model, load_model
from ..pair import check_plant
from .settings import ExportedController, ExportSettings
from .sources import _check_metric, export_controller

__all__ = ["main", "load_metric"]


def load_metric(path, model: Model | None = None) -> ca.Function:
    """Load a metric saved with ``casadi.Function.save``, refusing a bad file in one line.

    Parameters
    ----------
    path : str or Path
        The metric file.
    model : Model, optional
        When given, the metric's signature must match the plant's sizes, its
        ``M`` be finite, symmetric and positive definite and its ``K`` finite
        at sampled points of the boxes,
        and, in a report folder (``weights.npz`` beside it), the pair must
        have been trained for this plant (:func:`~ccm_casadi.pair.check_plant`).

    Returns
    -------
    casadi.Function
        ``(x, r) -> (M, K)``.

    Raises
    ------
    CacheError
        If the file is missing, is not a saved CasADi Function (empty,
        truncated, corrupt) or does not fit ``model`` as above; the
        message names the file and does not repeat CasADi's internal
        assertion text.
    """
    path = Path(path)
    if not path.is_file():
        raise CacheError(f"metric file {path} does not exist")
    try:
        metric = ca.Function.load(str(path))
    except Exception as exc:  # CasADi raises RuntimeError with its own internals
        raise CacheError(f"cannot read the metric file {path}: not a CasADi Function saved "
                         "with Function.save (empty, truncated or corrupt)") from exc
    if model is not None:
        try:
            _check_metric(model, metric)
        except ValueError as exc:
            raise CacheError(f"metric file {path} refused for plant {model.name!r}: "
                             f"{exc}") from exc
        beside = path.parent / "weights.npz"
        if beside.is_file():  # a report folder: its pair says which plant it was trained for
            check_plant(storage.read_npz(beside), model, beside)
    return metric


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m ccm_casadi.codegen",
        description="Generate the geodesic controller as plain C99 (ccm_controller.c/.h, "
                    "example_main.c, Makefile) for a scenario's trained metric.")
    parser.add_argument("scenario", nargs="?", default=None,
                        help="a scenario name (problems/NAME.toml) or a .toml path; gives the "
                             "plant and the default metric reports/NAME/metric.casadi")
    parser.add_argument("--out", required=True,
                        help="output folder: created, or replaced when it is empty or holds "
                             "only a previous export (any other folder is refused)")
    parser.add_argument("--metric", default=None,
                        help="metric (x, r) -> (M, K) saved with casadi.Function.save "
                             "(default with a scenario: reports/NAME/metric.casadi; "
                             "required without one)")
    parser.add_argument("--model", default=None,
                        help="plant model file, for the form without a scenario "
                             "(default: problems/cstr.py here, else the bundled one)")
    parser.add_argument("--degree", type=int, default=GeodesicSettings.degree,
                        help="Chebyshev degree of the geodesic "
                             f"(default: {GeodesicSettings.degree})")
    parser.add_argument("--nodes", type=int, default=GeodesicSettings.nodes,
                        help=f"quadrature nodes (default: {GeodesicSettings.nodes})")
    parser.add_argument("--quadrature", default=GeodesicSettings.quadrature,
                        choices=["gauss-legendre", "clenshaw-curtis"],
                        help=f"quadrature rule (default: {GeodesicSettings.quadrature})")
    parser.add_argument("--max-newton-steps", type=int, default=ExportSettings.max_newton_steps,
                        help="cap on the Newton iterations of one solve; reaching it returns "
                             "code 2 with the straight-line control "
                             f"(default: {ExportSettings.max_newton_steps})")
    parser.add_argument("--libm-tanh", action="store_true",
                        help="use libm's tanh in the kernels instead of the built-in faster "
                             "one of the same accuracy")
    parser.add_argument("--no-box-check", action="store_true",
                        help="do not flag inputs outside the certified boxes "
                             "(return code flag CCM_FLAG_OUTSIDE_BOX)")
    return parser


def _resolve_scenario(name: str) -> Path:
    from ..scenario import resolve_scenario

    return resolve_scenario(name)


def _default_model() -> Path:
    """The paper's plant: ``problems/cstr.py`` in the working folder, else the bundled one."""
    from ..scenario import bundled_problems

    here, bundled = Path("problems/cstr.py"), bundled_problems()
    return here if here.is_file() or bundled is None else bundled / "cstr.py"


def _plant_and_metric(args) -> tuple[Model, Path]:
    """The plant and the metric file the arguments name."""
    if args.scenario is None:
        if args.metric is None:
            raise ScenarioError("give a SCENARIO, or --metric path/to/metric.casadi "
                                "(and --model)")
        model = load_model(args.model if args.model is not None else _default_model())
        return model, Path(args.metric)
    from ..scenario import load_scenario

    if args.model is not None:
        raise ScenarioError("give the plant either by SCENARIO or by --model, not both")
    scenario = load_scenario(_resolve_scenario(args.scenario))
    if args.metric is not None:
        return scenario.model, Path(args.metric)
    metric_path = Path("reports") / scenario.name / "metric.casadi"
    if not metric_path.is_file():
        raise ScenarioError(f"no trained metric {metric_path}: run "
                            f"`python -m ccm_casadi.run {args.scenario}` first "
                            "(or pass --metric)")
    return scenario.model, metric_path


def _export_into(out: Path, model, metric, settings) -> ExportedController:
    """Write the controller into a new folder beside ``out``, then move it into place.

    As a run's report folder (:mod:`ccm_casadi.storage`): ``out`` is replaced
    only when it is empty or a folder the package wrote that holds nothing
    else (checked by :func:`~ccm_casadi.storage.check_output` before any work),
    and a failure leaves it as it was, never half of one export and half of
    another.
    """
    out = Path(os.path.abspath(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = storage.make_temporary(out)
    try:
        export_controller(model, metric, settings, tmp)
        storage.write_report_marker(tmp, __version__)
        storage.install_report(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ExportedController(directory=out, source=out / "ccm_controller.c",
                              header=out / "ccm_controller.h",
                              example=out / "example_main.c", makefile=out / "Makefile")


def main(argv=None) -> int:
    """Command line: ``python -m ccm_casadi.codegen SCENARIO --out DIR``.

    ``SCENARIO`` is a name (``problems/NAME.toml``) or a ``.toml`` path; the
    plant comes from the scenario and the metric defaults to
    ``reports/NAME/metric.casadi``, written by ``python -m ccm_casadi.run NAME``.
    Without a scenario, ``--model`` and ``--metric`` give the two directly.
    (``python -m ccm_casadi.export_c`` is the same command.)

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status: 0 on success, 2 on invalid input (unknown scenario, missing,
        corrupt or mismatched metric, invalid settings), with a one-line message.
    """
    args = _parser().parse_args(argv)
    try:
        storage.check_output(args.out)  # before any work: never overwrite a user's file
        model, metric_path = _plant_and_metric(args)
        metric = load_metric(metric_path, model)
        settings = ExportSettings(
            geodesic=GeodesicSettings(degree=args.degree, nodes=args.nodes,
                                      quadrature=args.quadrature),
            max_newton_steps=args.max_newton_steps, fast_tanh=not args.libm_tanh,
            check_boxes=not args.no_box_check)
        paths = _export_into(Path(args.out), model, metric, settings)
    except (CcmError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. a read-only file system, found only when writing
        print(f"error: --out {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"wrote {paths.source}, {paths.header}, {paths.example}, {paths.makefile}")
    return 0


if __name__ == "__main__":  # pragma: no cover - python -m ccm_casadi.codegen.cli
    sys.exit(main())
