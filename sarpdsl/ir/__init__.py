"""The normalized constraint IR: scalar residual constraints ``r_c(s, a, z) <= 0``.

Both the penalty compiler (repair) and the certification compiler consume this IR.
"""

from .abs import Abs
from .base import Expr
from .const import Const
from .constraint import Constraint, Sense
from .domain import CertifyDomain
from .gather import Gather
from .layout import Layout, Role, SignalInfo, TensorDecl
from .linear import Linear
from .reduce import Reduce
from .span import Span
from .spec import RepairOptions, SpecIR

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
