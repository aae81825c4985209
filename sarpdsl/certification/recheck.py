"""Re-check a certificate independently of the run that produced it.

    report = recheck_certificate(cert, spec, policy, predictor, samples=None)
    report.ok        # True iff every entry re-checks

For every (constraint, domain) entry of the certificate:

* the spec, the models and the thresholds must be the ones certified (sha256 of the spec source
  and of the model parameters; the oriented threshold recomputed from the spec);
* the verdict must agree with the per-box counts and volume fractions it reports
  (VIOLATED iff a box is violated, HOLDS iff every box holds and the proved volume is 1);
* **VIOLATED**: the counterexample must lie in its root box and violate the constraint when the
  plain models run in the covered dtype (float32: models cast to float32, state rounded to
  float32), with the recorded value;
* **HOLDS**: every root box must carry proof leaves that partition it (split paths, rebuilt bit
  for bit by the same float64 bisection), and every leaf is re-proved by an *independent* method:
  bound_propagation's CROWN (the certifier uses its own native CROWN on piecewise-linear nets;
  on tanh/sigmoid nets, where the certifier itself falls back to the library, this is a
  re-computation with the library's CROWN ∩ IBP, not an independent implementation), then
  the exact MILP (HiGHS, big-M constants from the library's CROWN ∩ IBP) on leaves
  with few unstable ReLUs, then further bisection with the independent engine, within
  ``time_budget`` seconds. The float error budget of `fperror` is added as in `certify`. On ReLU nets,
  leaves the library's CROWN cannot close are next tried with the certifier's own device-rounding
  bound (`NativeCrown(device_rounding=...)`; method ``native-crown-device``): a re-computation by the
  same implementation, not an independent one, needed on deep compositions where the budget
  added afterwards is too large. Entries proved from the policy's guard tail (method ``guard-tail``,
  `guard_proof`: action constraints that the final clip layers enforce for every finite input) are
  re-derived by the same code (a re-computation, not an independent proof) and checked at 32 random
  states per box;
* **coverage**: every domain the certificate covers (has entries for, or lists in its configuration)
  has exactly one entry per constraint it ensures, so a certificate with an entry removed does not
  re-check; the spec's domains it has no entry for at all are named in the report (a certificate of a
  subset of the domains claims nothing there);
* **UNKNOWN**: ``best_found`` is re-evaluated and must not exceed the reported bound (nor the
  threshold, which would make it a violation).

Root boxes of ``box`` domains come from the spec; ``around samples`` domains need the samples.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from torch import nn

from sarpdsl.certification.backend import Backend, BestOfBackend, BoundPropagationBackend, NativeCrown, preactivation_bounds
from sarpdsl.certification.certificate import Certificate, ConstraintResult, combine_verdicts
from sarpdsl.certification.compiler import CompiledNet, compile_constraints, compile_device, oriented_threshold
from sarpdsl.certification.falsify import PlainModels, verify_states
from sarpdsl.certification.fperror import SEMANTICS, ErrorModel, decision_margin, device_roundoff
from sarpdsl.certification.guard_proof import (
    GUARD_TAIL_BOX_METHOD,
    GUARD_TAIL_METHOD,
    finite_boxes,
    guard_tail_proof,
    tail_input_magnitude,
)
from sarpdsl.certification.milp import count_unstable, milp_max_rows
from sarpdsl.errors import CertificationError, DataError
from sarpdsl.ir import CertifyDomain, Constraint, SpecIR
from sarpdsl.networks.models import model_hash
from sarpdsl.networks.tracing import as_mlp

__all__ = ["EntryCheck", "RecheckReport", "recheck_certificate", "leaf_box", "parse_path"]


@dataclass
class EntryCheck:
    """The re-check of one (constraint, domain) entry: ``ok`` plus what was checked and what failed."""

    name: str
    domain: str
    verdict: str
    ok: bool = True
    problems: list[str] = field(default_factory=list)
    methods: dict[str, int] = field(default_factory=dict)  # re-proof method -> number of leaves
    checked: list[str] = field(default_factory=list)

    def fail(self, msg: str) -> None:
        self.ok = False
        self.problems.append(msg)

    def line(self) -> str:
        head = f"{'OK' if self.ok else 'FAIL':<5} {self.verdict:<8} {self.name} @ {self.domain}"
        if not self.ok:
            return f"{head}: " + "; ".join(self.problems)
        what = "; ".join(self.checked)
        if self.methods:
            what += " (" + ", ".join(f"{m}: {n}" for m, n in sorted(self.methods.items())) + ")"
        return f"{head}: {what}"


@dataclass
class RecheckReport:
    ok: bool
    entries: list[EntryCheck]
    problems: list[str]  # certificate-level problems (hashes, overall verdict, dtype, missing entries)
    semantics: str
    time_s: float
    uncovered_domains: list[str] = field(default_factory=list)  # the spec's domains the certificate has no entry for

    def lines(self) -> list[str]:
        out = [f"FAIL  {p}" for p in self.problems]
        out += [e.line() for e in self.entries]
        if self.uncovered_domains:
            out.append(f"note  the certificate does not cover the spec's domain(s) {', '.join(self.uncovered_domains)} "
                       "(certified with a subset of domains): nothing is claimed there")
        out.append(f"recheck: {'OK' if self.ok else 'FAILED'} ({self.semantics} semantics, "
                   f"{sum(e.ok for e in self.entries)}/{len(self.entries)} entries re-checked, {self.time_s:.1f} s)")
        return out


def parse_path(path: str) -> list[tuple[int, int]]:
    """``"d:b,d:b"`` -> [(dim, half)]; raises CertificationError on malformed text."""
    if not path:
        return []
    out = []
    for tok in path.split(","):
        d, _, b = tok.partition(":")
        if not (d.isdigit() and b in ("0", "1")):
            raise CertificationError(f"malformed split path token {tok!r} in {path!r}")
        out.append((int(d), int(b)))
    return out


def leaf_box(lower: np.ndarray, upper: np.ndarray, path: str) -> tuple[np.ndarray, np.ndarray]:
    """The leaf a split path selects: bisect at ``0.5 * (lo + hi)`` exactly as the procedure does."""
    lo, hi = np.array(lower, dtype=np.float64), np.array(upper, dtype=np.float64)
    for d, b in parse_path(path):
        if not 0 <= d < lo.size:
            raise CertificationError(f"split path {path!r} names dimension {d}, the box has {lo.size}")
        mid = 0.5 * (lo[d] + hi[d])
        if b == 0:
            hi[d] = mid
        else:
            lo[d] = mid
    return lo, hi


def _partitions(paths: list[str]) -> bool:
    """True iff the leaves form a partition of the root box (a complete, prefix-free binary split tree)."""
    seqs = [tuple(parse_path(p)) for p in paths]
    if len(set(seqs)) != len(seqs):
        return False

    def complete(group: list[tuple[tuple[int, int], ...]], depth: int) -> bool:
        if len(group) == 1 and len(group[0]) == depth:
            return True
        if any(len(s) == depth for s in group):
            return False  # a leaf and a deeper leaf under it overlap
        dims = {s[depth][0] for s in group}
        if len(dims) != 1:
            return False  # siblings must split the same dimension
        halves = [[s for s in group if s[depth][1] == b] for b in (0, 1)]
        return all(halves) and all(complete(h, depth + 1) for h in halves)

    return bool(seqs) and complete(seqs, 0)


class _Prover:
    """Independent re-proof of leaves of one constraint: other bound engine, exact MILP, bisection."""

    def __init__(self, net: CompiledNet, errors: ErrorModel, rows: np.ndarray, margin: float, deadline: float,
                 milp_max_unstable: int = 128, max_extra_depth: int = 12) -> None:
        self.net = net
        self.errors = errors
        self.rows = rows
        self.margin = margin
        self.deadline = deadline
        # piecewise-linear nets: the library's CROWN, independent of the certifier's native CROWN;
        # tanh/sigmoid nets: the library's CROWN and IBP (the certifier's fallback engine: an
        # independent re-computation, not an independent implementation)
        if net.relu_only:
            self.engine: Backend = BoundPropagationBackend("crown")
            self.engine_name = "bound_propagation-crown"
        else:
            self.engine = BestOfBackend([BoundPropagationBackend("crown"), BoundPropagationBackend("ibp")], "crown-ibp")
            self.engine_name = "bound_propagation-crown∩ibp"
        self.milp_max_unstable = milp_max_unstable
        self.max_extra_depth = max_extra_depth
        self.device_net: CompiledNet | None = None

    def _bounds(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        raw = self.engine.upper(self.net, lo, hi)
        res, _, _ = self.errors.residual_upper(raw, lo, hi)
        return res[:, self.rows].max(1)

    def _milp(self, lo: np.ndarray, hi: np.ndarray) -> float | None:
        """Sound residual bound from the exact MILP on one box, or None if not applicable/solved."""
        if not self.net.relu_only or time.perf_counter() > self.deadline:
            return None
        pre = self._library_preactivations(lo[None], hi[None])
        pre = self.errors.widen_preactivations(pre, lo[None], hi[None])
        if int(count_unstable(pre, self.net)[0]) > self.milp_max_unstable:
            return None
        left = self.deadline - time.perf_counter()
        res = milp_max_rows(self.net, self.rows, lo, hi, [(p[0][0], p[1][0]) for p in pre], time_limit=max(0.1, min(60.0, left)))
        if not res.exact:
            return None
        raw = np.full((1, self.net.out_dim), math.inf)
        raw[0, self.rows] = res.upper
        out, _, _ = self.errors.residual_upper(raw, lo[None], hi[None])
        return float(out[0, self.rows].max())

    def _library_preactivations(self, lo: np.ndarray, hi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per-layer pre-activation bounds from bound_propagation's CROWN ∩ IBP (not the native CROWN)."""
        ibp = preactivation_bounds(self.net, lo, hi, method="ibp")
        crown = BoundPropagationBackend("crown")
        out = []
        for depth, (lb, ub) in enumerate(ibp):
            clb, cub = crown.interval(self.net, depth, lo, hi)
            out.append((np.maximum(lb, clb), np.minimum(ub, cub)))
        return out

    def prove(self, lo: np.ndarray, hi: np.ndarray) -> tuple[list[str], list[str]]:
        """Re-prove boxes lo, hi (N, Ds). -> (method per box or "", failure message per box or "")."""
        n = lo.shape[0]
        methods = [""] * n
        fails = [""] * n
        ub = self._bounds(lo, hi)
        todo = []
        for i in range(n):
            if ub[i] <= -self.margin:
                methods[i] = self.engine_name
            else:
                todo.append(i)
        if todo and self.device_net is not None:
            # the certifier's own NativeCrown with device rounding (a re-computation, not an independent
            # implementation): deep compositions, where the budget the independent engines add is too large
            u = device_roundoff(self.errors.semantics)
            dev = NativeCrown(device_rounding=u).upper(self.device_net, lo[todo], hi[todo])[:, self.rows].max(1)
            for i, v in zip(todo, dev):
                if v <= -self.margin:
                    methods[i] = "native-crown-device"
            todo = [i for i in todo if not methods[i]]
        for i in todo:
            m = self._milp(lo[i], hi[i])
            if m is not None and m <= -self.margin:
                methods[i] = "milp"
                continue
            ok, worst = self._bisect(lo[i], hi[i])
            if ok:
                methods[i] = f"{self.engine_name}+bisection"
            else:
                fails[i] = f"bound {worst:.6g} > -margin {-self.margin:.3g} (residual) after bisection"
        return methods, fails

    def _bisect(self, lo: np.ndarray, hi: np.ndarray) -> tuple[bool, float]:
        boxes = [(lo, hi)]
        for _ in range(self.max_extra_depth):
            if time.perf_counter() > self.deadline:
                break
            kids_lo, kids_hi = [], []
            for blo, bhi in boxes:
                w = bhi - blo
                d = int(np.argmax(w))
                if not w[d] > 0:
                    return False, math.inf
                mid = 0.5 * (blo[d] + bhi[d])
                a_hi, b_lo = bhi.copy(), blo.copy()
                a_hi[d], b_lo[d] = mid, mid
                kids_lo += [blo, b_lo]
                kids_hi += [a_hi, bhi]
            klo, khi = np.stack(kids_lo), np.stack(kids_hi)
            ub = self._bounds(klo, khi)
            open_k = [k for k in range(len(kids_lo)) if not ub[k] <= -self.margin]
            if not open_k:
                return True, float(ub.max())
            if len(open_k) > 256:
                return False, float(ub.max())
            boxes = [(klo[k], khi[k]) for k in open_k]
        return False, math.inf


def _domain_boxes(dom: CertifyDomain, samples: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
    if dom.kind == "around_samples" and samples is None:
        return None
    return dom.boxes(samples)


def recheck_certificate(
    cert: Certificate,
    spec: SpecIR,
    policy: nn.Module,
    predictor: nn.Module | None = None,
    *,
    samples: np.ndarray | None = None,
    time_budget: float = 120.0,
    progress: bool = False,
) -> RecheckReport:
    """Re-check every entry of ``cert`` for these models and spec (see the module docstring).

    samples: (N, Ds) states for ``around samples`` domains (required to re-check them).
    time_budget: wall seconds for re-proving HOLDS leaves (shared by the entries).
    """
    t0 = time.perf_counter()
    policy = as_mlp(policy, "policy")  # exact layer types, no hooks: what torch runs is what is re-checked
    predictor = None if predictor is None else as_mlp(predictor, "predictor")
    problems: list[str] = []
    semantics = cert.dtype
    if samples is not None:  # (N, Ds) or (N, *state sizes), as certify accepts them
        samples = spec.layout.state.flat_rows(np.asarray(samples, dtype=np.float64), "samples", DataError)
    if semantics not in SEMANTICS:
        raise CertificationError(f"the certificate covers dtype {semantics!r}; recheck knows {', '.join(SEMANTICS)}")
    if hashlib.sha256(spec.source.encode()).hexdigest() != cert.spec.get("sha256"):
        problems.append(f"the spec {spec.path} is not the certified spec (sha256 differs)")
    if model_hash(policy) != (cert.models.get("policy") or {}).get("sha256"):
        problems.append("the policy is not the certified policy (sha256 of its parameters differs)")
    pred_rec = cert.models.get("predictor")
    pred_hash = None if pred_rec is None else pred_rec.get("sha256")
    if (predictor is None) != (pred_rec is None) or (predictor is not None and model_hash(predictor) != pred_hash):
        problems.append("the predictor is not the certified predictor")
    declared = cert.declared_verdict if cert.declared_verdict is not None else cert.verdict
    if combine_verdicts([c.verdict for c in cert.constraints]) != declared or not cert.constraints:
        problems.append(f"the overall verdict {declared} does not combine the entries' verdicts")
    domains = {d.name: d for d in spec.domains}
    problems += _coverage_problems(cert, domains)
    models = PlainModels.of(spec.layout, policy, predictor, semantics)
    nets: dict[str, CompiledNet] = {}
    entries: list[EntryCheck] = []
    deadline = t0 + max(0.0, float(time_budget))
    for entry in cert.constraints:
        chk = EntryCheck(entry.name, entry.domain, entry.verdict)
        entries.append(chk)
        dom = domains.get(entry.domain)
        if dom is None:
            chk.fail(f"the spec has no certify domain `{entry.domain}`")
            continue
        cons = tuple(dom.constraints)
        idx = [i for i, c in enumerate(cons) if c.name == entry.name]
        if not idx:
            chk.fail(f"domain `{entry.domain}` does not ensure `{entry.name}`")
            continue
        ci = idx[0]
        if dom.name not in nets:
            nets[dom.name] = compile_constraints(spec.layout, models.policy, models.predictor, cons)
        net = nets[dom.name]
        try:
            _check_entry(chk, entry, cert, dom, cons, ci, net, models, samples, deadline, semantics)
        except CertificationError as exc:
            chk.fail(str(exc))
        if progress:
            print(f"  recheck: {chk.line()}", file=sys.stderr, flush=True)
    ok = not problems and all(e.ok for e in entries)
    covered = {e.domain for e in cert.constraints}
    return RecheckReport(ok, entries, problems, semantics, time.perf_counter() - t0,
                         [name for name in domains if name not in covered])


def _coverage_problems(cert: Certificate, domains: dict[str, CertifyDomain]) -> list[str]:
    """Every domain the certificate covers (has an entry for, or lists in its configuration) must have exactly
    one entry per constraint it ensures: a certificate with an entry removed does not re-check."""
    out: list[str] = []
    listed = [d.get("name") for d in ((cert.provenance or {}).get("config") or {}).get("domains") or []
              if isinstance(d, dict)]
    count = Counter((e.domain, e.name) for e in cert.constraints)
    for name in dict.fromkeys([*listed, *(e.domain for e in cert.constraints)]):
        dom = domains.get(str(name))
        if dom is None:
            continue  # reported per entry (or: a listed domain the spec does not declare)
        for c in dom.constraints:
            n = count.get((dom.name, c.name), 0)
            if n != 1:
                out.append(f"domain `{dom.name}`: {'no' if n == 0 else n} entries for `{c.name}` (the certificate "
                           "must have exactly one per constraint the domain ensures)")
    for name in listed:
        if name not in domains:
            out.append(f"the certificate's configuration lists the domain `{name}`, which the spec does not declare")
    return out


def _check_entry(
    chk: EntryCheck,
    entry: ConstraintResult,
    cert: Certificate,
    dom: CertifyDomain,
    cons: tuple[Constraint, ...],
    ci: int,
    net: CompiledNet,
    models: PlainModels,
    samples: np.ndarray | None,
    deadline: float,
    semantics: str,
) -> None:
    con = cons[ci]
    thr = oriented_threshold(con)
    if entry.threshold != thr:
        chk.fail(f"threshold {entry.threshold!r} is not the spec's {thr!r}")
    margin = float(entry.margin)
    if not (margin >= 0 and math.isfinite(margin)) or margin != float(cert.margin):
        chk.fail(f"margin {entry.margin!r} is not the certificate's margin {cert.margin!r} (or negative)")
    boxes = _domain_boxes(dom, samples)
    if boxes is None:
        chk.fail(f"domain `{dom.name}` is `around samples`: give the samples (--samples) to re-check its boxes")
        return
    lo_all, hi_all = boxes
    n_boxes = lo_all.shape[0]
    counts = entry.boxes
    if counts.get("total") != n_boxes:
        chk.fail(f"the entry counts {counts.get('total')} boxes, the domain has {n_boxes}")
        return
    expected = combine_verdicts(
        ["VIOLATED"] * counts.get("violated", 0) + ["UNKNOWN"] * counts.get("unknown", 0) + ["HOLDS"] * counts.get("holds", 0)
    )
    if counts.get("holds", 0) + counts.get("violated", 0) + counts.get("unknown", 0) != n_boxes or expected != entry.verdict:
        chk.fail(f"verdict {entry.verdict} disagrees with the box counts {counts}")
    vf = entry.volume_fraction
    if entry.verdict == "HOLDS" and vf.get("holds") != 1.0:
        chk.fail(f"HOLDS but the proved volume fraction is {vf.get('holds')!r}, not 1")
    if entry.verdict != "HOLDS" and vf.get("holds", 0.0) == 1.0 and counts.get("holds") == n_boxes:
        chk.fail(f"verdict {entry.verdict} but every box and all the volume are reported proved")
    start, stop = net.constraint_rows[ci]
    rows = np.arange(start, stop)
    if entry.counterexample is not None and entry.verdict != "VIOLATED":
        chk.fail(f"a {entry.verdict} entry carries a counterexample")
    if entry.verdict == "VIOLATED":
        _check_counterexample(chk, entry, con, models, lo_all, hi_all, thr)
    if entry.best_found is not None:
        _check_best_found(chk, entry, con, models, lo_all, hi_all, thr)
    if entry.verdict == "HOLDS":
        if not entry.upper_bound <= thr - margin:
            chk.fail(f"HOLDS but upper_bound {entry.upper_bound!r} > threshold - margin {thr - margin!r}")
        _check_proofs(chk, entry, net, models, con, cons, rows, lo_all, hi_all, margin, deadline, semantics)


def _check_counterexample(
    chk: EntryCheck, entry: ConstraintResult, con: Constraint, models: PlainModels, lo: np.ndarray, hi: np.ndarray, thr: float
) -> None:
    cex = entry.counterexample
    if cex is None:
        chk.fail("VIOLATED without a counterexample")
        return
    state = np.asarray(cex["state"], dtype=np.float64)
    b = int(cex["box"])
    if not 0 <= b < lo.shape[0] or state.shape != lo[b].shape:
        chk.fail(f"counterexample box {b} / state shape {state.shape} do not match the domain")
        return
    if not (np.all(state >= lo[b]) and np.all(state <= hi[b])):
        chk.fail(f"the counterexample lies outside its root box {b}")
        return
    res = verify_states(models, con, state[None, :])[0]
    k = int(np.argmax(res))
    if not float(res[k]) > 0.0:
        chk.fail(f"the counterexample does not violate the constraint in {models.semantics} (residual {float(res[k]):.6g})")
        return
    value = float(res[k]) + thr
    if not abs(value - float(cex["value"])) <= 1e-9 * (1.0 + abs(value)):
        chk.fail(f"the counterexample's value is {value!r} in {models.semantics}, the certificate says {cex['value']!r}")
        return
    if not entry.upper_bound >= value:
        chk.fail(f"upper_bound {entry.upper_bound!r} is below the counterexample's value {value!r}")
        return
    chk.checked.append(f"counterexample re-evaluated in {models.semantics}: value {value:.6g} > threshold {thr:.6g}")


def _check_best_found(
    chk: EntryCheck, entry: ConstraintResult, con: Constraint, models: PlainModels, lo: np.ndarray, hi: np.ndarray, thr: float
) -> None:
    best = entry.best_found
    assert best is not None
    state = np.asarray(best["state"], dtype=np.float64)
    b = int(best["box"])
    if not 0 <= b < lo.shape[0] or state.shape != lo[b].shape or not (np.all(state >= lo[b]) and np.all(state <= hi[b])):
        chk.fail("best_found lies outside its root box")
        return
    value = float(np.max(verify_states(models, con, state[None, :])[0])) + thr
    if not abs(value - float(best["value"])) <= 1e-9 * (1.0 + abs(value)):
        chk.fail(f"best_found re-evaluates to {value!r}, the certificate says {best['value']!r}")
    elif not entry.upper_bound >= value:
        chk.fail(f"best_found {value!r} exceeds the reported upper_bound {entry.upper_bound!r}")
    elif entry.verdict != "VIOLATED" and value > thr:
        chk.fail(f"best_found {value!r} violates the threshold {thr!r} but the verdict is {entry.verdict}")
    elif entry.verdict == "UNKNOWN":
        chk.checked.append(f"gap: best found {value:.6g} <= max <= bound {entry.upper_bound:.6g}")


def _check_tail_proof(chk: EntryCheck, entry: ConstraintResult, models: PlainModels, con: Constraint,
                      by_box: dict[int, dict[str, Any]], lo_all: np.ndarray, hi_all: np.ndarray, semantics: str) -> None:
    """A guard-tail entry (`guard_proof`): the proof is re-derived from the policy's tail (a re-computation by the
    same code, not an independent one), and the models are evaluated at 32 random points of every box."""
    for b, p in by_box.items():
        if [str(leaf[0]) for leaf in p["leaves"]] != [""] or not (
                np.array_equal(np.asarray(p["lower"]), lo_all[b]) and np.array_equal(np.asarray(p["upper"]), hi_all[b])):
            chk.fail(f"the guard-tail proof of box {b} is not one root leaf of the domain's box")
            return
    unit = device_roundoff(semantics)
    box_dependent = any(leaf[1] == GUARD_TAIL_BOX_METHOD for p in by_box.values() for leaf in p["leaves"])
    mag = tail_input_magnitude(models.policy, lo_all, hi_all, unit) if box_dependent else None
    tp = guard_tail_proof(models.layout, models.policy, [con], unit, mag).get(con.name)
    thr = oriented_threshold(con)
    if tp is None:
        chk.fail("the certificate cites a guard-tail proof, but the policy's tail does not prove this constraint")
        return
    if not finite_boxes(models.policy, lo_all, hi_all, unit).all():
        chk.fail("the guard-tail proof needs finite values on every box; the magnitude bound does not give them")
        return
    if not entry.upper_bound >= tp.bound + thr:
        chk.fail(f"upper_bound {entry.upper_bound!r} is below the guard tail's bound {tp.bound + thr!r}")
        return
    rng = np.random.default_rng(0)
    pts = lo_all[:, None, :] + (hi_all - lo_all)[:, None, :] * rng.random((lo_all.shape[0], 32, lo_all.shape[1]))
    worst = float(np.max(verify_states(models, con, pts.reshape(-1, lo_all.shape[1]))))
    if not worst <= tp.bound:
        chk.fail(f"a sampled residual {worst!r} exceeds the guard tail's bound {tp.bound!r}")
        return
    chk.methods = {f"{tp.method} (re-computation)": lo_all.shape[0]}
    chk.checked.append(f"{lo_all.shape[0]} box(es): the guard-tail proof re-derived (bound {tp.bound:.3g}), "
                       f"{pts.shape[0] * pts.shape[1]} sampled states below it")


def _check_proofs(
    chk: EntryCheck,
    entry: ConstraintResult,
    net: CompiledNet,
    models: PlainModels,
    con: Constraint,
    cons: tuple[Constraint, ...],
    rows: np.ndarray,
    lo_all: np.ndarray,
    hi_all: np.ndarray,
    margin: float,
    deadline: float,
    semantics: str,
) -> None:
    by_box = {int(p["box"]): p for p in entry.proofs}
    if not by_box:  # e.g. a version-1 certificate: prove every root box from scratch instead
        by_box = {b: {"box": b, "lower": lo_all[b].tolist(), "upper": hi_all[b].tolist(), "leaves": [("", "none", math.inf)]}
                  for b in range(lo_all.shape[0])}
        chk.checked.append("no proof leaves recorded: root boxes proved from scratch")
    missing = [b for b in range(lo_all.shape[0]) if b not in by_box]
    if missing:
        chk.fail(f"no proof recorded for box(es) {missing[:5]}{'...' if len(missing) > 5 else ''}")
        return
    if all(leaf[1] in (GUARD_TAIL_METHOD, GUARD_TAIL_BOX_METHOD) for p in by_box.values() for leaf in p["leaves"]):
        _check_tail_proof(chk, entry, models, con, by_box, lo_all, hi_all, semantics)
        return
    leaves_lo, leaves_hi, origin = [], [], []
    for b in range(lo_all.shape[0]):
        p = by_box[b]
        if not (np.array_equal(np.asarray(p["lower"]), lo_all[b]) and np.array_equal(np.asarray(p["upper"]), hi_all[b])):
            chk.fail(f"the proof of box {b} is for a different box than the domain's")
            return
        paths = [str(leaf[0]) for leaf in p["leaves"]]
        worst_leaf = max((float(leaf[2]) for leaf in p["leaves"] if leaf[1] != "none"), default=-math.inf)
        if not entry.upper_bound >= worst_leaf:
            chk.fail(f"upper_bound {entry.upper_bound!r} is below the bound {worst_leaf!r} of a proof leaf of box {b}")
            return
        if not _partitions(paths):
            chk.fail(f"the proof leaves of box {b} do not partition it")
            return
        for path in paths:
            llo, lhi = leaf_box(lo_all[b], hi_all[b], path)
            leaves_lo.append(llo)
            leaves_hi.append(lhi)
            origin.append((b, path))
    errors = ErrorModel(net, models.layout, models.policy, models.predictor, cons, semantics)
    dm = decision_margin(margin, net.thresholds)
    prover = _Prover(net, errors, rows, dm, deadline)
    # the certifier's device-rounding bound, for the leaves the independent engines cannot close
    prover.device_net = compile_device(models.layout, models.policy, models.predictor, cons) if net.relu_only else None
    methods, fails = prover.prove(np.stack(leaves_lo), np.stack(leaves_hi))
    bad = [(o, f) for o, f in zip(origin, fails) if f]
    if bad:
        (b, path), msg = bad[0]
        chk.fail(f"{len(bad)} of {len(origin)} proof leaves not re-proved, e.g. box {b} leaf {path or 'root'!r}: {msg}")
        return
    chk.methods = dict(Counter(methods))
    chk.checked.append(f"{lo_all.shape[0]} box(es), {len(origin)} leaves re-proved independently")
