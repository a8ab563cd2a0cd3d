"""The four generated files, filled in from the templates in ``templates/``.

The templates are plain C (and a Makefile) with ``${name}`` placeholders,
filled with :class:`string.Template`; only the braced form is a placeholder, so
``$(CC)`` and ``$@`` in the Makefile need no escaping.
"""

from __future__ import annotations

import string
from functools import lru_cache
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

from ..certificate import casadi_metric_batch
from ..curves import GeodesicSettings, curve_basis, quadrature_rule
from ..model import Model, box_points
from .kernels import node_kernels, work_sizes
from .settings import MAX_UNKNOWNS, ExportedController, ExportSettings, as_export_settings

__all__ = ["generate_sources", "export_controller", "fill_template", "FILE_NAMES"]

#: Names of the generated files, in the order :func:`generate_sources` returns them.
FILE_NAMES = ("ccm_controller.h", "ccm_controller.c", "example_main.c", "Makefile")


class _Template(string.Template):
    """``string.Template`` whose only placeholders are ``${name}``."""

    pattern = r"""\$(?:
        (?P<escaped>(?!))|
        (?P<named>(?!))|
        \{(?P<braced>[_a-z][_a-z0-9]*)\}|
        (?P<invalid>(?!))
    )"""


@lru_cache(maxsize=None)
def _template(name: str) -> _Template:
    text = resources.files(__package__).joinpath("templates", name).read_text(encoding="utf-8")
    return _Template(text)


def fill_template(template: str, **values) -> str:
    """The file ``templates/<template>`` with its ``${name}`` placeholders filled.

    Parameters
    ----------
    template : str
        File name in ``ccm_casadi/codegen/templates``.
    **values
        One value per placeholder (``str()`` of each is written).

    Returns
    -------
    str
        The filled text.

    Raises
    ------
    KeyError
        If a placeholder has no value.
    """
    return _template(template).substitute(**values)


def _c_double(v: float) -> str:
    v = float(v)
    if not np.isfinite(v):
        raise ValueError(f"cannot write the non-finite constant {v} into C")
    return repr(v)


def _c_array(values) -> str:
    return "{" + ", ".join(_c_double(v) for v in np.asarray(values, dtype=float).ravel()) + "}"


def _box_text(box, symbol: str) -> str:
    return ", ".join(f"{symbol}{i + 1} in [{lo:g}, {hi:g}]" for i, (lo, hi) in enumerate(box))


def _check_metric(model: Model, metric: ca.Function) -> None:
    n, m, l = model.n, model.m, model.l
    if metric.n_in() != 2 or metric.n_out() < 2:
        raise ValueError("metric must be a Function (x, r) -> (M, K)")
    if metric.size_in(0) != (n, 1) or metric.size_in(1) != (l, 1):
        raise ValueError(f"metric inputs must be ({n}, 1) and ({l}, 1), got "
                         f"{metric.size_in(0)} and {metric.size_in(1)}")
    if metric.size_out(0) != (n, n) or metric.size_out(1) != (m, n):
        raise ValueError(f"metric outputs must be ({n}, {n}) and ({m}, {n}), got "
                         f"{metric.size_out(0)} and {metric.size_out(1)}")
    _check_metric_values(model, metric)


#: Points of the state and parameter boxes where an exported metric is checked.
CHECK_POINTS = 64


def _check_metric_values(model: Model, metric: ca.Function) -> None:
    """Refuse a metric whose ``M`` is not finite and positive definite, or ``K`` not finite.

    A sampled check (:data:`CHECK_POINTS` points of ``𝒳 × ℛ`` and the boxes'
    centre), not a proof: it catches a metric of NaNs or an indefinite one
    before it is written into C, where the geodesic would fail at run time.
    """
    n, boxes = model.n, np.vstack([model.state_box, model.parameter_box])
    points = np.vstack([boxes.mean(axis=1), box_points(boxes, CHECK_POINTS)])
    count = points.shape[0]
    M, K = casadi_metric_batch(metric)(points[:, :n], points[:, n:])
    for i in range(count):
        fault = _metric_fault(M[i], K[i])
        if fault:
            raise ValueError(f"metric: {fault} at x = {points[i, :n].tolist()}, r = "
                             f"{points[i, n:].tolist()} (checked at {count} points of the "
                             "state and parameter boxes)")


def _metric_fault(M: np.ndarray, K: np.ndarray) -> str:
    """What is wrong with ``(M, K)`` at one point ('' if nothing)."""
    if not np.all(np.isfinite(M)):
        return "M is not finite"
    if not np.all(np.isfinite(K)):
        return "K is not finite"
    if not np.max(np.abs(M - M.T)) <= 1e-9 * np.max(np.abs(M)):
        return "M is not symmetric"
    lowest = float(np.linalg.eigvalsh(M)[0])
    return "" if lowest > 0 else f"M is not positive definite (λ_min = {lowest:.3g})"


def _header(model: Model, settings: ExportSettings, nz: int) -> str:
    geo = settings.geodesic
    outside = ""
    if settings.check_boxes:
        outside = fill_template("outside_box_code.h.in",
                                state_box=_box_text(model.state_box, "x"),
                                parameter_box=_box_text(model.parameter_box, "r"))
    return fill_template("ccm_controller.h.in", name=model.name, n=model.n, m=model.m,
                         l=model.l, nz=nz, degree=geo.degree, nodes=geo.nodes,
                         quadrature=geo.quadrature, box=_box_text(model.input_box, "u"),
                         max_newton=settings.max_newton_steps, outside_box_code=outside)


def _driver(model: Model, settings: ExportSettings, nz: int, funs: list) -> str:
    geo = settings.geodesic
    s, w = quadrature_rule(geo.nodes, geo.quadrature)
    basis, basis_derivative = curve_basis(geo.degree, s)
    return fill_template(
        "driver.c.in", n=model.n, m=model.m, l=model.l, nz=nz, nq=s.size, nb=geo.degree - 1,
        s_nodes=_c_array(s), w_nodes=_c_array(w), b_table=_c_array(basis),
        db_table=_c_array(basis_derivative), max_newton=int(settings.max_newton_steps),
        max_backtracks=int(settings.max_backtracks),
        solution_tol=_c_double(settings.solution_tol), chord_tol=_c_double(settings.chord_tol),
        grad_tol=_c_double(settings.grad_tol), armijo=_c_double(settings.armijo),
        u_lo=_c_array(model.input_box[:, 0]), u_hi=_c_array(model.input_box[:, 1]),
        f_point=funs[0].name(), f_grad=funs[1].name(), f_energy=funs[2].name(),
        f_control=funs[3].name(), **work_sizes(funs))


def _entry_points(model: Model, settings: ExportSettings) -> str:
    if not settings.check_boxes:
        return fill_template("entry_points.c.in")
    return fill_template("entry_points_box_check.c.in",
                         x_lo=_c_array(model.state_box[:, 0]),
                         x_hi=_c_array(model.state_box[:, 1]),
                         r_lo=_c_array(model.parameter_box[:, 0]),
                         r_hi=_c_array(model.parameter_box[:, 1]))


def _example(model: Model) -> str:
    n, m, l = model.n, model.m, model.l
    state_mid = model.state_box.mean(axis=1)
    demo_point = np.concatenate([state_mid,
                                 state_mid + 0.1 * np.diff(model.state_box, axis=1).ravel(),
                                 model.input_box.mean(axis=1), model.parameter_box.mean(axis=1)])
    return fill_template("example_main.c.in", name=model.name, n=n, m=m, l=l,
                         group=2 * n + m + l, m_minus_1=m - 1,
                         demo=" ".join(f"{v:g}" for v in demo_point))


def generate_sources(model: Model, metric: ca.Function,
                     settings: ExportSettings | GeodesicSettings | None = None) -> dict:
    """The text of the four generated files, by file name.

    Parameters
    ----------
    model : Model
        The plant (sizes, input box and, for the box check, state and
        parameter boxes).
    metric : casadi.Function
        ``(x, r) -> (M, K)``, as for :class:`~ccm_casadi.geodesic.GeodesicController`.
    settings : ExportSettings or GeodesicSettings, optional
        Export settings (a bare ``GeodesicSettings`` is wrapped with defaults).

    Returns
    -------
    dict
        ``{"ccm_controller.h": str, "ccm_controller.c": str, "example_main.c": str,
        "Makefile": str}``.

    Raises
    ------
    ValueError
        If the metric's signature does not match the model, its ``M`` is not
        finite and positive definite or its ``K`` not finite at a sampled point
        of the boxes (:data:`CHECK_POINTS`), a constant to
        write is not finite, or the geodesic has more than
        :data:`~ccm_casadi.codegen.settings.MAX_UNKNOWNS` unknowns.
    """
    settings = as_export_settings(settings)
    _check_metric(model, metric)
    nz = model.n * (settings.geodesic.degree - 1)
    if nz > MAX_UNKNOWNS:
        raise ValueError(f"the geodesic of degree {settings.geodesic.degree} has {nz} unknowns "
                         f"on this {model.n}-state plant; the C kernel takes at most "
                         f"{MAX_UNKNOWNS} (two {nz} × {nz} matrices on the stack): lower "
                         "--degree")
    if metric.is_a("MXFunction"):
        metric = metric.expand()
    funs, kernel_code = node_kernels(metric, model.n, model.l)
    source = fill_template("ccm_controller.c.in", name=model.name,
                           fast_tanh=fill_template("fast_tanh.c.in") if settings.fast_tanh
                           else "",
                           casadi_version=ca.__version__, kernels=kernel_code,
                           driver=_driver(model, settings, nz, funs),
                           entry_points=_entry_points(model, settings))
    return {"ccm_controller.h": _header(model, settings, nz), "ccm_controller.c": source,
            "example_main.c": _example(model),
            "Makefile": fill_template("Makefile.in", cflags=settings.cflags)}


def export_controller(model: Model, metric: ca.Function,
                      settings: ExportSettings | GeodesicSettings | None,
                      out_dir) -> ExportedController:
    """Write the C controller, its header, a demo and a Makefile into ``out_dir``.

    Parameters
    ----------
    model : Model
        The plant (sizes and boxes).
    metric : casadi.Function
        ``(x (n x 1), r (l x 1)) -> (M (n x n), K (m x n))``.
    settings : ExportSettings or GeodesicSettings or None
        Export settings; a ``GeodesicSettings`` is wrapped with default Newton
        settings, ``None`` means all defaults.
    out_dir : str or Path
        Output folder, created if missing; existing files of the same names are
        overwritten.

    Returns
    -------
    ExportedController
        Paths of the written files.
    """
    sources = generate_sources(model, metric, settings)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, text in sources.items():
        (out / name).write_text(text)
    return ExportedController(directory=out, source=out / "ccm_controller.c",
                              header=out / "ccm_controller.h",
                              example=out / "example_main.c", makefile=out / "Makefile")
