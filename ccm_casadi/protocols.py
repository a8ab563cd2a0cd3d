"""The three parts of the adaptive loop, as protocols: controller, estimator, reference.

:func:`~ccm_casadi.closed_loop.simulate` takes any objects with these
interfaces (structural typing: nothing needs to inherit from them). Each part
has one verb, ``step``, and ``reset`` (start a new run), and each ``step``
returns a result with the same four fields, :class:`StepResult`:

``success``
    whether the part produced what was asked (a converged solve);
``status``
    the solver's status text or the reason of a failure;
``seconds``
    wall time of the call;
``stats``
    a :class:`~ccm_casadi.solvers.SolverStats` of the solver that produced
    the answer (``solver`` names it: ``"ipopt"``, ``"newton"`` …), or None.

The package's parts are :class:`~ccm_casadi.geodesic.GeodesicController`
(:class:`Controller`), :class:`~ccm_casadi.mhe.MovingHorizonEstimator` and
:class:`~ccm_casadi.mhe.HeldEstimate` (:class:`Estimator`) and
:class:`~ccm_casadi.reference.ReferenceGenerator` (:class:`Reference`).
``isinstance(obj, Controller)`` works (the protocols are runtime checkable;
only the methods' presence is checked). For objects written before the
protocols, :func:`~ccm_casadi.closed_loop.simulate` also accepts the old verbs
``control``, ``update`` and ``solve`` (e.g. the compiled
:class:`~ccm_casadi.codegen.CClosedLoopController`, whose results lack
``status``, ``seconds`` and ``stats``).
"""

from __future__ import annotations

import functools
import inspect
from typing import Protocol, runtime_checkable

import numpy as np

from .solvers import SolverStats

__all__ = ["StepResult", "ControlStep", "EstimateStep", "ReferenceStep", "Controller",
           "Estimator", "Reference", "old_verb"]


@runtime_checkable
class StepResult(Protocol):
    """The fields every part's step result has.

    Attributes
    ----------
    success : bool
        Whether the part produced what was asked.
    status : str
        Solver status or reason of a failure.
    seconds : float
        Wall time of the call.
    stats : SolverStats or None
        What the solver did.
    """

    success: bool
    status: str
    seconds: float
    stats: SolverStats | None


class ControlStep(StepResult, Protocol):
    """A controller's step result (e.g. :class:`~ccm_casadi.geodesic.GeodesicResult`).

    Attributes
    ----------
    u : numpy.ndarray, shape (m,)
        The (saturated) input to apply.
    distance : float
        Riemannian distance between the reference and the state.
    saturated : bool
        Whether the input box clipped the control.
    fallback : bool
        Whether a fallback (the straight line) replaced the geodesic.
    outside_box : bool
        Whether an input lay outside the certified boxes.
    """

    u: np.ndarray
    distance: float
    saturated: bool
    fallback: bool
    outside_box: bool


class EstimateStep(StepResult, Protocol):
    """An estimator's step result (e.g. :class:`~ccm_casadi.mhe.EstimateResult`).

    Attributes
    ----------
    estimate : numpy.ndarray, shape (l,)
        The new estimate (the previous one when ``success`` is false).
    """

    estimate: np.ndarray


class ReferenceStep(StepResult, Protocol):
    """A reference's step result (e.g. :class:`~ccm_casadi.reference.ReferenceResult`).

    Attributes
    ----------
    x_ref : numpy.ndarray, shape (n,)
        Reference state ``x*``.
    u_ref : numpy.ndarray, shape (m,)
        Reference input ``u*``.
    """

    x_ref: np.ndarray
    u_ref: np.ndarray


@runtime_checkable
class Controller(Protocol):
    """Turns a state, a reference and an estimate into an input."""

    def reset(self) -> None:
        """Start a new run (forget warm starts)."""

    def step(self, x, x_ref, u_ref, r_hat) -> ControlStep:
        """One control step.

        Parameters
        ----------
        x : array_like, shape (n,)
            Measured state.
        x_ref : array_like, shape (n,)
            Reference state ``x*``.
        u_ref : array_like, shape (m,)
            Reference input ``u*``.
        r_hat : array_like, shape (l,)
            Parameter estimate.

        Returns
        -------
        ControlStep
        """


@runtime_checkable
class Estimator(Protocol):
    """Updates the parameter estimate from the measured history."""

    def reset(self) -> None:
        """Start a new run (forget any summary of past data)."""

    def step(self, states, inputs, previous_estimate) -> EstimateStep:
        """One estimator update.

        Parameters
        ----------
        states : array_like, shape (k + 1, n)
            Measured states ``x_0 … x_k``.
        inputs : array_like, shape (k, m)
            Applied inputs ``u_0 … u_{k−1}``.
        previous_estimate : array_like, shape (l,)
            The current estimate.

        Returns
        -------
        EstimateStep
        """


@runtime_checkable
class Reference(Protocol):
    """Gives a model-feasible ``(x*, u*)`` for a setpoint and an estimate."""

    def reset(self) -> None:
        """Start a new run (forget warm starts)."""

    def step(self, x_sp, estimate) -> ReferenceStep:
        """One reference computation.

        Parameters
        ----------
        x_sp : array_like, shape (n,)
            Setpoint.
        estimate : array_like, shape (l,)
            Parameter estimate.

        Returns
        -------
        ReferenceStep
        """


def old_verb(step, name: str):
    """The old verb of a part (``control``, ``update``, ``solve``) as a method calling ``step``.

    The closed loop called the parts by these names before the protocols; the
    method keeps them working and is documented as ``step`` (its Parameters
    and the sections after them).

    Parameters
    ----------
    step : function
        The class's ``step`` method (numpydoc docstring with a Parameters section).
    name : str
        The old verb.

    Returns
    -------
    function
        ``name(self, ...)``, the same as ``self.step(...)``.
    """
    @functools.wraps(step)
    def same_as_step(self, *args, **kwargs):
        return self.step(*args, **kwargs)

    doc = inspect.cleandoc(step.__doc__)
    same_as_step.__doc__ = ("The same as :meth:`step` (the name the closed loop used before the "
                            "protocols).\n\n" + doc[doc.index("Parameters\n"):])
    same_as_step.__name__ = name
    same_as_step.__qualname__ = step.__qualname__.rsplit(".", 1)[0] + "." + name
    return same_as_step
