"""sarpdsl: safety-aware repair of learned robot policies with predictive models, and certification.

Public API (lazily imported so ``import sarpdsl`` stays fast)::

    spec = sarpdsl.load_spec("specs/prosthesis_pressure_full.sarp")
    result = sarpdsl.repair(spec, policy, predictor, data)
    cert = sarpdsl.certify(spec, result.policy, predictor, samples=states)
"""

from __future__ import annotations

import importlib
from typing import Any

from sarpdsl.errors import (
    CertificationError,
    DataError,
    InfeasibleRepairError,
    ModelFormatError,
    RepairError,
    SarpError,
    ShapeError,
    SpecError,
    SpecSemanticError,
    SpecSyntaxError,
)

__version__ = "0.1.0"

# public name -> defining module (imported on first use)
_LAZY = {
    "load_spec": "sarpdsl.language.spec",
    "parse_spec": "sarpdsl.language.spec",
    "SpecIR": "sarpdsl.ir",
    "load_model": "sarpdsl.networks.models",
    "save_model": "sarpdsl.networks.models",
    "mlp": "sarpdsl.networks.models",
    "load_any_model": "sarpdsl.networks.onnx_io",
    "export_onnx": "sarpdsl.networks.onnx_io",
    "import_onnx": "sarpdsl.networks.onnx_io",
    "repair": "sarpdsl.repairing.sarp",
    "RepairResult": "sarpdsl.repairing.sarp",
    "certify": "sarpdsl.certification",
    "Certificate": "sarpdsl.certification",
    "repair_until_certified": "sarpdsl.certification",
    "qp_repair": "sarpdsl.repairing.qp",
    "feasibility": "sarpdsl.repairing.ceiling",
    "FeasibilityResult": "sarpdsl.repairing.ceiling",
}

__all__ = [
    "__version__",
    "CertificationError",
    "DataError",
    "InfeasibleRepairError",
    "ModelFormatError",
    "RepairError",
    "SarpError",
    "ShapeError",
    "SpecError",
    "SpecSemanticError",
    "SpecSyntaxError",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sarpdsl' has no attribute {name!r}")
