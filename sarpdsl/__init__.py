"""sarpdsl: safety-aware repair of learned robot policies with predictive models, and certification.

The public API is ``sarpdsl.__all__`` (imported lazily, so ``import sarpdsl`` stays fast). Every
function that takes a spec takes a path to a ``.sarp`` file, the spec text, or a `SpecIR`; every
function that takes a model takes an ``nn.Sequential`` MLP or an ``nn.Module`` whose forward chains
Linear layers and activations, in float32 or float64. Example (run by tests/test_api_names.py)::

    from pathlib import Path

    import numpy as np
    import torch

    import sarpdsl

    SPEC = '''
    state  x[4]
    action a[2]
    constraint a_max: a <= 0.2
    certify box:
        over x in [-0.5, 0.5]
        ensure a_max
    '''
    Path("limits.sarp").write_text(SPEC)
    spec = sarpdsl.load_spec("limits.sarp")               # a SpecIR; the path or SPEC itself work as well
    torch.manual_seed(0)
    policy = sarpdsl.mlp(4, [16], 2)                      # or your own nn.Module
    states = np.random.default_rng(0).uniform(-0.5, 0.5, (256, 4))
    result = sarpdsl.repair(spec, policy, None, states, progress=False)
    print("repair:", result.violations_before, "->", result.violations_after, "violating states")
    cert = sarpdsl.certify(spec, result.policy, time_budget=10)
    print("certify:", cert.verdict)                       # safe on the samples is not safe on the box
    loop = sarpdsl.repair_until_certified("limits.sarp", policy, None, states, margin=0.02,
                                          certify_options={"time_budget": 10})
    print("repair until certified:", loop.certificate.verdict, "after", loop.rounds, "rounds")
"""

from __future__ import annotations

import importlib
from typing import Any

from sarpdsl.errors import (
    CertificationError,
    DataError,
    InfeasibleRepairError,
    ModelFormatError,
    OutputError,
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
    "feasibility": "sarpdsl.certification.ceiling",
    "predictor_switch": "sarpdsl.certification.switch",
    "FeasibilityResult": "sarpdsl.certification.ceiling",
}

__all__ = [
    "__version__",
    "CertificationError",
    "DataError",
    "InfeasibleRepairError",
    "ModelFormatError",
    "OutputError",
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
        value = getattr(importlib.import_module(_LAZY[name]), name)
        # Cache it: later lookups skip this hook. No submodule may be named like a public name
        # (tests/test_api_names.py), so an import can never rebind it to a module.
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sarpdsl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
