"""Evaluate a CasADi ``SX`` graph on intervals or affine forms by walking its instructions.

The plant's model and the metric network are CasADi graphs. A Function's
instruction list (``n_instructions``, ``instruction_id``,
``instruction_input``, ``instruction_output``, ``instruction_constant``) is
decoded once into plain data (:class:`GraphProgram`, picklable, so it can be
sent to Dask workers) and then replayed with the rigorous operations of
:class:`~ccm_casadi.interval.Interval` or :class:`~ccm_casadi.affine.Affine`.
So every bound is computed from the very expressions the model and the
network are written in, Jacobians included (they are CasADi's exact ones).

An operation without a rigorous rule raises
:class:`~ccm_casadi.errors.VerificationError` when the program is built, and
a power whose exponent is not a constant integer when it is first evaluated
(the exponent is a value of the graph): either way before any bound is
claimed. Constants are exact doubles; an operation on two
constants left in the instruction list is done in interval arithmetic (rounded
outward). What is bounded is the graph as CasADi holds it: CasADi already
folds constant subexpressions when the expressions are built (rounded to
nearest, like the model file's own Python arithmetic on its constants) and
applies exact identities such as ``sqrt(x)**2 → x`` (found by an audit). That
graph is the plant and the metric that training, the online controller and the
C export evaluate too, and on the domain, where the written expressions are
defined, the identities do not change their values.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .affine import Affine
from .errors import VerificationError
from .interval import Interval, _int_pow

__all__ = ["GraphProgram"]

_UNARY = {ca.OP_NEG: "__neg__", ca.OP_SQ: "sq", ca.OP_TWICE: "twice", ca.OP_INV: "reciprocal",
          ca.OP_EXP: "exp", ca.OP_LOG: "log", ca.OP_SQRT: "sqrt", ca.OP_TANH: "tanh",
          ca.OP_FABS: "fabs"}
_COMMUTATIVE = {ca.OP_ADD: "__add__", ca.OP_MUL: "__mul__", ca.OP_FMIN: "fmin",
                ca.OP_FMAX: "fmax"}
_POW = (ca.OP_POW, ca.OP_CONSTPOW)
_CONST, _INPUT, _OUTPUT, _ASSIGN = ca.OP_CONST, ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_ASSIGN
_SUPPORTED = set(_UNARY) | set(_COMMUTATIVE) | set(_POW) | {
    ca.OP_SUB, ca.OP_DIV, _CONST, _INPUT, _OUTPUT, _ASSIGN}


@dataclass(frozen=True)
class GraphProgram:
    """The decoded instruction list of a CasADi ``SX`` Function.

    Parameters
    ----------
    name : str
        Name of the Function.
    instructions : tuple
        ``(op, out, in0, in1, constant)`` per instruction.
    in_sizes : tuple of int
        Number of entries of each input.
    out_shapes : tuple of (int, int)
        Shape of each output.
    out_positions : tuple of tuple of int
        Column-major position of each structural nonzero of each output.
    """

    name: str
    instructions: tuple
    in_sizes: tuple
    out_shapes: tuple
    out_positions: tuple

    @classmethod
    def from_function(cls, fn: ca.Function) -> "GraphProgram":
        """Decode a CasADi Function (an ``MX`` one is expanded to ``SX`` first).

        Parameters
        ----------
        fn : casadi.Function
            The Function; inputs must be column vectors.

        Returns
        -------
        GraphProgram

        Raises
        ------
        VerificationError
            If an instruction has no rigorous interval or affine rule.
        """
        if not fn.is_a("SXFunction"):
            fn = fn.expand()
        program = []
        for k in range(fn.n_instructions()):
            op = fn.instruction_id(k)
            if op not in _SUPPORTED:
                raise VerificationError(
                    f"operation code {op} in CasADi function {fn.name()!r} has no rigorous "
                    "bound; the verifier cannot bound this model")
            ins, outs = fn.instruction_input(k), fn.instruction_output(k)
            const = float(fn.instruction_constant(k)) if op == _CONST else 0.0
            program.append((op, tuple(outs), tuple(ins), const))
        return cls(fn.name(), tuple(program), tuple(fn.nnz_in(i) for i in range(fn.n_in())),
                   tuple(fn.size_out(i) for i in range(fn.n_out())),
                   tuple(tuple(fn.sparsity_out(i).find()) for i in range(fn.n_out())))

    def __call__(self, *args) -> list:
        """Enclosures of every output.

        Parameters
        ----------
        *args : list of Interval or list of Affine
            One list per input with one scalar (shape ``(N,)``) enclosure per entry.

        Returns
        -------
        list of list
            Per output, its dense column-major entries (structural zeros are the
            float ``0.0``).
        """
        work = {}
        outs = [[0.0] * (r * c) for r, c in self.out_shapes]
        for op, dst, src, const in self.instructions:
            if op == _CONST:
                work[dst[0]] = const
            elif op == _INPUT:
                work[dst[0]] = args[src[0]][src[1]]
            elif op == _OUTPUT:
                outs[dst[0]][self.out_positions[dst[0]][dst[1]]] = work[src[0]]
            elif op == _ASSIGN:
                work[dst[0]] = work[src[0]]
            elif op in _UNARY:
                work[dst[0]] = getattr(_number(work[src[0]]), _UNARY[op])()
            else:
                work[dst[0]] = _binary(op, work[src[0]], work[src[1]])
        return outs


def _number(v):
    """Constants become degenerate intervals so every operation on them is rounded outward."""
    return Interval.point(np.float64(v)) if isinstance(v, float) else v


def _with_constant(op, a, const: float, const_first: bool):
    """Affine ``a`` with a constant: scaling and shifting need no general product."""
    if op == ca.OP_MUL:
        return a.scale(const)
    if op == ca.OP_ADD:
        return a.shift(const)
    if op == ca.OP_SUB:
        return (-a).shift(const) if const_first else a.shift(-const)
    if op == ca.OP_DIV and not const_first and const != 0.0:
        inv = Interval.point(np.float64(1.0)) / Interval.point(np.float64(const))
        return a * inv
    return None


def _binary(op, a, b):
    if isinstance(a, Affine) and isinstance(b, float) or isinstance(b, Affine) and isinstance(
            a, float):
        out = (_with_constant(op, a, b, False) if isinstance(a, Affine)
               else _with_constant(op, b, a, True))
        if out is not None:
            return out
    if op in _POW:
        return _int_pow(_number(a), b if not isinstance(b, float) else Interval.point(b))
    if isinstance(b, Affine) and not isinstance(a, Affine):
        # keep the affine operand on the left
        if op in _COMMUTATIVE:
            return getattr(b, _COMMUTATIVE[op])(_number(a))
        if op == ca.OP_SUB:
            return (-b) + _number(a)
        return b.reciprocal() * _number(a)  # OP_DIV
    a = _number(a)
    if isinstance(a, Interval) and isinstance(b, float):
        b = Interval.point(np.float64(b))
    if op in _COMMUTATIVE:
        return getattr(a, _COMMUTATIVE[op])(b)
    if op == ca.OP_SUB:
        return a - b
    return a / b
