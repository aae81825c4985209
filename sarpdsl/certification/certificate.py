"""The certificate: per (constraint, domain) verdicts, bounds, counterexamples, provenance; stable JSON.

JSON schema (version 2; documented in docs/certification.md, read by the HTML report and `recheck`)::

    {"format": "sarpdsl-certificate", "version": 2,
     "verdict": "HOLDS|VIOLATED|UNKNOWN",
     "spec": {"path", "sha256"},
     "models": {"policy": {"sha256", "path"}, "predictor": {...} | null},
     "backend", "margin", "dtype": "float32|float64", "seed",
     "error_model": {...},                 # what the float error budget covers (fperror.py)
     "constraints": [{"name", "domain", "sense", "unit", "source", "verdict", "upper_bound", "threshold",
                      "margin", "worst_instance", "counterexample", "best_found", "boxes",
                      "volume_fraction": {"holds", "refuted_at_point", "open"},
                      "error_budget": {"max_inference", "max_arithmetic", "per_box"},
                      "proofs": [{"box", "lower", "upper", "leaves": [[path, method, bound], ...]}],
                      "time_s"}],
     "regions": [{"constraint", "domain", "box", "lower", "upper", "verdict", "closed_by" (HOLDS only)}],
     "timings": {"total_s", "bound_s", "falsify_s", "split_s"},
     "provenance": {...}}

Version 1 certificates (float64 semantics, no proofs) are still read.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sarpdsl.errors import CertificationError
from sarpdsl.networks.models import atomic_write_bytes

__all__ = ["Certificate", "ConstraintResult", "FORMAT_TAG", "VERDICTS", "combine_verdicts", "GUARD_TAIL_METHOD",
           "GUARD_TAIL_BOX_METHOD", "leaf_methods", "methods_text", "tail_proof_note"]

FORMAT_TAG = "sarpdsl-certificate"
VERSION = 2
READABLE_VERSIONS = (1, 2)
VERDICTS = ("HOLDS", "VIOLATED", "UNKNOWN")
VOLUME_KEYS = ("holds", "refuted_at_point", "open")
# proof-leaf methods of the guard-tail proofs (`guard_proof`): for every finite input / on the certified boxes
GUARD_TAIL_METHOD = "guard-tail"
GUARD_TAIL_BOX_METHOD = "guard-tail-box"


def leaf_methods(proofs: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """Method -> number of proof leaves, over an entry's ``proofs`` (`ConstraintResult.proofs` or its JSON)."""
    return dict(Counter(str(leaf[1]) for p in proofs for leaf in p.get("leaves") or []))


def methods_text(counts: Mapping[str, int], empty: str = "—") -> str:
    """``leaf_methods`` counts as ``"method (n), ..."`` in method order, or ``empty``."""
    return ", ".join(f"{m} ({n})" for m, n in sorted(counts.items())) or empty


def tail_proof_note(verdict: str, methods: Collection[str]) -> str:
    """The summary-line note of a HOLDS entry proved from the policy's guard tail only, else ""."""
    if verdict != "HOLDS" or not methods:
        return ""
    if set(methods) == {GUARD_TAIL_METHOD}:
        return "; proved from the policy's final guard layer (guard-tail)"
    if set(methods) <= {GUARD_TAIL_METHOD, GUARD_TAIL_BOX_METHOD}:
        return "; proved from the policy's final guard layer on these boxes (guard-tail-box)"
    return ""


def combine_verdicts(verdicts: list[str]) -> str:
    """VIOLATED if any, else UNKNOWN if any, else HOLDS (HOLDS for an empty list is not allowed)."""
    if not verdicts:
        return "UNKNOWN"
    if "VIOLATED" in verdicts:
        return "VIOLATED"
    if "UNKNOWN" in verdicts:
        return "UNKNOWN"
    return "HOLDS"


def _num(x: float) -> float | str:
    """JSON has no inf/nan: write them as strings "inf"/"-inf"/"nan" (read back by `_float`)."""
    x = float(x)
    if math.isfinite(x):
        return x
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _float(x: Any) -> float:
    return float(x)  # float("inf") parses the string form too


@dataclass
class ConstraintResult:
    """One (constraint, domain) entry. Oriented quantities: see the module docstring / docs.

    ``upper_bound``: sound upper bound of the oriented quantity over the whole domain and
    all instances (for UNKNOWN: the largest bound over the open and proved leaves after
    splitting); HOLDS requires ``upper_bound <= threshold - margin``.
    ``best_found``: the largest oriented value verified at a concrete input, ``{"value", "state",
    "box", "instance"}`` (None if no input was evaluated); the true maximum lies in
    [best_found.value, upper_bound].
    ``volume_fraction``: ``holds`` (proved), ``refuted_at_point`` (leaves in which a violating
    point was found; the rest of such a leaf is not known to violate) and ``open``; sum 1.
    ``error_budget``: the largest float32-inference and float64-arithmetic terms added to a bound,
    and per root box the largest total term (oriented-quantity units).
    ``proofs``: for every proved root box, its leaves ``[split path, method, bound]``.
    """

    name: str
    domain: str
    sense: str
    unit: str | None
    source: str
    verdict: str
    upper_bound: float
    threshold: float
    margin: float
    worst_instance: str
    counterexample: dict[str, Any] | None
    boxes: dict[str, int]
    volume_fraction: dict[str, float]
    time_s: float
    best_found: dict[str, Any] | None = None
    error_budget: dict[str, Any] = field(default_factory=dict)
    proofs: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "domain": self.domain,
            "sense": self.sense,
            "unit": self.unit,
            "source": self.source,
            "verdict": self.verdict,
            "upper_bound": _num(self.upper_bound),
            "threshold": _num(self.threshold),
            "margin": float(self.margin),
            "worst_instance": self.worst_instance,
            "counterexample": None
            if self.counterexample is None
            else {
                "state": [float(v) for v in self.counterexample["state"]],
                "value": _num(self.counterexample["value"]),
                "instance": str(self.counterexample["instance"]),
                "box": int(self.counterexample["box"]),
            },
            "best_found": None
            if self.best_found is None
            else {
                "value": _num(self.best_found["value"]),
                "state": [float(v) for v in self.best_found["state"]],
                "box": int(self.best_found["box"]),
                "instance": str(self.best_found.get("instance", "")),
            },
            "boxes": {k: int(self.boxes.get(k, 0)) for k in ("total", "holds", "violated", "unknown")},
            "volume_fraction": {k: float(self.volume_fraction.get(k, 0.0)) for k in VOLUME_KEYS},
            "error_budget": {
                "max_inference": _num(self.error_budget.get("max_inference", 0.0)),
                "max_arithmetic": _num(self.error_budget.get("max_arithmetic", 0.0)),
                "per_box": [_num(v) for v in self.error_budget.get("per_box", [])],
            },
            "proofs": [
                {
                    "box": int(p["box"]),
                    "lower": [float(v) for v in p["lower"]],
                    "upper": [float(v) for v in p["upper"]],
                    "leaves": [[str(path), str(method), _num(bound)] for path, method, bound in p["leaves"]],
                }
                for p in self.proofs
            ],
            "time_s": float(self.time_s),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ConstraintResult:
        cex = d.get("counterexample")
        best = d.get("best_found")
        vf = {k: float(v) for k, v in d.get("volume_fraction", {}).items()}
        if "open" not in vf and "unknown" in vf:  # version 1: "violated" was a whole-leaf volume
            vf = {"holds": vf.get("holds", 0.0), "refuted_at_point": vf.get("violated", 0.0), "open": vf["unknown"]}
        budget = d.get("error_budget") or {}
        return cls(
            name=str(d["name"]),
            domain=str(d["domain"]),
            sense=str(d["sense"]),
            unit=d.get("unit"),
            source=str(d.get("source", "")),
            verdict=str(d["verdict"]),
            upper_bound=_float(d["upper_bound"]),
            threshold=_float(d["threshold"]),
            margin=float(d["margin"]),
            worst_instance=str(d.get("worst_instance", "")),
            counterexample=None
            if cex is None
            else {
                "state": [float(v) for v in cex["state"]],
                "value": _float(cex["value"]),
                "instance": str(cex.get("instance", "")),
                "box": int(cex.get("box", 0)),
            },
            boxes={k: int(v) for k, v in d.get("boxes", {}).items()},
            volume_fraction=vf,
            time_s=float(d.get("time_s", 0.0)),
            best_found=None
            if best is None
            else {
                "value": _float(best["value"]),
                "state": [float(v) for v in best["state"]],
                "box": int(best.get("box", 0)),
                "instance": str(best.get("instance", "")),
            },
            error_budget={
                "max_inference": _float(budget.get("max_inference", 0.0)),
                "max_arithmetic": _float(budget.get("max_arithmetic", 0.0)),
                "per_box": [_float(v) for v in budget.get("per_box", [])],
            },
            proofs=[
                {
                    "box": int(p["box"]),
                    "lower": [float(v) for v in p["lower"]],
                    "upper": [float(v) for v in p["upper"]],
                    "leaves": [(str(a), str(b), _float(c)) for a, b, c in p["leaves"]],
                }
                for p in d.get("proofs", [])
            ],
        )


@dataclass
class Certificate:
    """The result of `certify`. ``verdict`` is the overall verdict over all entries."""

    spec: dict[str, Any]
    models: dict[str, Any]
    backend: str
    margin: float
    seed: int
    constraints: list[ConstraintResult]
    regions: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    dtype: str = "float64"
    error_model: dict[str, Any] = field(default_factory=dict)
    # the overall verdict as written in a loaded JSON (None if built in memory); `recheck` compares it
    declared_verdict: str | None = None
    # not in the JSON: every verified counterexample (one per violated root box and constraint), (M, Ds)
    box_counterexamples: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def verdict(self) -> str:
        return combine_verdicts([c.verdict for c in self.constraints])

    @property
    def all_hold(self) -> bool:
        """True iff there is at least one entry and every entry HOLDS."""
        return bool(self.constraints) and all(c.verdict == "HOLDS" for c in self.constraints)

    def counterexamples(self) -> np.ndarray:
        """-> (M, Ds) float64: the counterexample states of all VIOLATED entries (M may be 0)."""
        rows = [c.counterexample["state"] for c in self.constraints if c.counterexample is not None]
        if not rows:
            dim = 0
            for r in self.regions:
                dim = len(r.get("lower", []))
                break
            return np.zeros((0, dim))
        return np.asarray(rows, dtype=np.float64)

    def entry(self, name: str, domain: str | None = None) -> ConstraintResult:
        for c in self.constraints:
            if c.name == name and (domain is None or c.domain == domain):
                return c
        raise KeyError((name, domain))

    def summary(self) -> str:
        """One line per entry, e.g. ``HOLDS     collision @ box: bound 0.031 <= 0.1 - 1e-06``."""
        lines = [f"overall: {self.verdict}"]
        for c in self.constraints:
            unit = f" {c.unit}" if c.unit else ""
            frac = c.volume_fraction
            line = (
                f"{c.verdict:<9} {c.name} @ {c.domain}: upper bound {c.upper_bound:.6g}{unit} vs threshold "
                f"{c.threshold:.6g}{unit} (margin {c.margin:g}); boxes {c.boxes.get('holds', 0)}/{c.boxes.get('total', 0)} "
                f"proved; volume proved {frac.get('holds', 0.0):.3%}"
            )
            line += tail_proof_note(c.verdict, leaf_methods(c.proofs))
            if c.verdict == "UNKNOWN":
                line += f", open {frac.get('open', 0.0):.3%} (budget spent)"
                if c.best_found is not None:
                    line += f"; best found {float(c.best_found['value']):.6g}{unit} (the maximum lies between)"
            cex = c.counterexample
            if c.verdict == "VIOLATED" and cex is not None:
                state = [float(v) for v in cex.get("state", [])]
                shown = ", ".join(f"{v:.6g}" for v in state[:6]) + (", ..." if len(state) > 6 else "")
                line += f"; counterexample value {float(cex['value']):.6g}{unit} at s = [{shown}] (plain models, {self.dtype})"
            lines.append(line)
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT_TAG,
            "version": VERSION,
            "verdict": self.verdict,
            "spec": dict(self.spec),
            "models": self.models,
            "backend": self.backend,
            "margin": float(self.margin),
            "dtype": self.dtype,
            "error_model": self.error_model,
            "seed": int(self.seed),
            "constraints": [c.to_json() for c in self.constraints],
            "regions": [
                {
                    "constraint": str(r["constraint"]),
                    "domain": str(r["domain"]),
                    "box": int(r["box"]),
                    "lower": [float(v) for v in r["lower"]],
                    "upper": [float(v) for v in r["upper"]],
                    "verdict": str(r["verdict"]),
                    **({"closed_by": str(r["closed_by"])} if r.get("closed_by") else {}),
                }
                for r in self.regions
            ],
            "timings": {k: float(self.timings.get(k, 0.0)) for k in ("total_s", "bound_s", "falsify_s", "split_s")},
            "provenance": self.provenance,
        }

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2, allow_nan=False)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the JSON atomically."""
        atomic_write_bytes(path, (self.dumps() + "\n").encode())

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Certificate:
        if not isinstance(d, dict) or d.get("format") != FORMAT_TAG:
            raise CertificationError(f"not a sarpdsl certificate (missing format tag {FORMAT_TAG!r})")
        if d.get("version") not in READABLE_VERSIONS:
            raise CertificationError(
                f"unsupported certificate version {d.get('version')!r}; "
                f"this sarpdsl reads {', '.join(map(str, READABLE_VERSIONS))}"
            )
        try:
            return cls(
                spec=dict(d["spec"]),
                models=dict(d["models"]),
                backend=str(d["backend"]),
                margin=float(d["margin"]),
                seed=int(d["seed"]),
                constraints=[ConstraintResult.from_json(c) for c in d["constraints"]],
                regions=list(d.get("regions", [])),
                timings={k: float(v) for k, v in d.get("timings", {}).items()},
                provenance=dict(d.get("provenance", {})),
                dtype=str(d.get("dtype", "float64")),
                error_model=dict(d.get("error_model") or {}),
                declared_verdict=None if d.get("verdict") is None else str(d.get("verdict")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CertificationError(f"malformed certificate JSON: {exc}") from exc

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Certificate:
        try:
            with open(path, encoding="utf-8") as fh:
                data = json.load(fh)
        except (OSError, json.JSONDecodeError) as exc:
            raise CertificationError(f"{path}: cannot read certificate JSON: {exc}") from exc
        return cls.from_json(data)
