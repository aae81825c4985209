"""The normalized constraint IR: scalar residual constraints ``r_c(s, a, z) <= 0``.

Both the penalty compiler (repair) and the certification compiler consume this IR.
"""

from sarpdsl.ir.abs import Abs
from sarpdsl.ir.base import Expr
from sarpdsl.ir.const import Const
from sarpdsl.ir.constraint import Constraint, Sense
from sarpdsl.ir.domain import CertifyDomain
from sarpdsl.ir.gather import Gather
from sarpdsl.ir.layout import Layout, Role, SignalInfo, TensorDecl
from sarpdsl.ir.linear import Linear
from sarpdsl.ir.reduce import Reduce
from sarpdsl.ir.span import Span
from sarpdsl.ir.spec import RepairOptions, SpecIR

__all__ = [
    "Abs",
    "CertifyDomain",
    "Const",
    "Constraint",
    "Expr",
    "Gather",
    "Layout",
    "Linear",
    "Reduce",
    "RepairOptions",
    "Role",
    "Sense",
    "SignalInfo",
    "Span",
    "SpecIR",
    "TensorDecl",
]
