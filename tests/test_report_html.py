"""The HTML certificate report: content, escaping of hostile strings, no network loads, validation."""

from __future__ import annotations

import base64
import copy
import json
import re
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sarpdsl.certification.report import load_certificate, pick_projection_dims, render_certificate_html, validate_certificate
from sarpdsl.errors import CertificationError

EVIL = '<script>alert(1)</script>"onload=alert(2) \'><img src=x onerror=alert(3)> <a href="https://evil.example/x">$\\x$'


def _constraint(name: str, domain: str, verdict: str, ub: float, thr: float, *, sense: str = "<=", cex: Any = None) -> dict:
    return {
        "name": name,
        "domain": domain,
        "sense": sense,
        "unit": "N",
        "source": f"{name}: pressure[1..4]@t < 50 N   # {EVIL}",
        "verdict": verdict,
        "upper_bound": ub,
        "threshold": thr,
        "margin": 1e-6,
        "worst_instance": "t=3, sensor=2",
        "counterexample": cex,
        "boxes": {"total": 4, "holds": 2, "violated": 1 if verdict == "VIOLATED" else 0, "unknown": 1},
        "volume_fraction": {"holds": 0.5, "violated": 0.25, "unknown": 0.25},
        "time_s": 0.125,
    }


def example_certificate(name: str = "pressure", domain: str = "around_val", spec_path: str = "specs/p.sarp") -> dict:
    rng = np.random.default_rng(0)
    regions = []
    # a 3-D domain split along dim 2: low half HOLDS, high half VIOLATED/UNKNOWN; dims 0, 1 unsplit
    for k in range(8):
        lo = [-1.0, -1.0, -1.0 + k * 0.25]
        hi = [1.0, 1.0, -1.0 + (k + 1) * 0.25]
        verdict = "HOLDS" if k < 4 else ("VIOLATED" if k < 6 else "UNKNOWN")
        regions.append({"constraint": name, "domain": domain, "box": 0, "lower": lo, "upper": hi, "verdict": verdict})
    cex = {"state": [0.1, -0.2, 0.6], "value": 50.5, "instance": "t=3, sensor=2", "box": 0}
    return {
        "format": "sarpdsl-certificate",
        "version": 1,
        "verdict": "VIOLATED",
        "spec": {"path": spec_path, "sha256": "ab" * 32},
        "models": {"policy": {"sha256": "cd" * 32, "path": "policy.onnx"}, "predictor": {"sha256": "ef" * 32, "path": None}},
        "backend": "crown",
        "margin": 1e-6,
        "dtype": "float64",
        "seed": 0,
        "constraints": [
            _constraint(name, domain, "VIOLATED", 51.25, 50.0, cex=cex),
            _constraint("clearance", domain, "HOLDS", -0.31, -0.3, sense=">="),
            _constraint("rate", "global", "UNKNOWN", float(rng.uniform(5.0, 6.0)), 5.0),
        ],
        "regions": regions,
        "timings": {"total_s": 1.5, "bound_s": 0.5, "falsify_s": 0.5, "split_s": 0.5},
        "provenance": {"versions": {"torch": "2.13.0", "sarpdsl": "0.1.0"}, "torch_threads": 1, "config": {"note": "seed 0"}},
    }


class _TagCollector(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, list[tuple[str, str | None]]]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, attrs))


def _parse(html: str) -> list[tuple[str, list[tuple[str, str | None]]]]:
    p = _TagCollector()
    p.feed(html)
    p.close()
    return p.tags


def _strip_images(html: str) -> str:
    return re.sub(r'src="data:image/png;base64,[A-Za-z0-9+/=]+"', 'src="data:..."', html)


def test_report_has_all_sections_and_numbers() -> None:
    html = render_certificate_html(example_certificate())
    assert html.startswith("<!DOCTYPE html>")
    for heading in ("Summary", "Bound vs. threshold", "Regions", "Counterexamples", "Provenance"):
        assert f"<h2>{heading}</h2>" in html
    text = _strip_images(html)
    assert "51.25" in text and "50.5" in text and ">VIOLATED<" in text and ">HOLDS<" in text and ">UNKNOWN<" in text
    assert "min ≥ 0.31 N (needs ≥ 0.3 N)" in text  # '>=' constraint shown in the user's orientation
    assert "ab" * 32 in text and "cd" * 32 in text and "2.13.0" in text
    assert "safe <em>according to the predictive model</em>" in text
    # the split dim (2) is on the region projection axes
    assert "s[2]" in text
    # plots are inline PNGs that decode
    imgs = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(imgs) >= 2
    assert all(base64.b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for i in imgs)


def test_hostile_strings_are_escaped_and_nothing_is_fetched() -> None:
    cert = example_certificate(name=EVIL, domain=EVIL, spec_path=f"specs/{EVIL}.sarp")
    cert["models"]["policy"]["path"] = EVIL
    cert["constraints"][0]["counterexample"]["instance"] = EVIL
    cert["constraints"][0]["worst_instance"] = EVIL
    cert["provenance"]["config"] = {EVIL: EVIL}
    cert["backend"] = EVIL
    html = render_certificate_html(cert)
    text = _strip_images(html)
    low = text.lower()
    assert "<script" not in low
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "&quot;onload=alert(2)" in text
    # parse the real markup: hostile text must not have become tags or attributes
    tags = _parse(html)
    names = {t for t, _ in tags}
    assert names <= {"html", "head", "meta", "title", "style", "body", "h1", "h2", "h3", "p", "ul", "li", "span", "em", "code",
                     "table", "tr", "th", "td", "img", "details", "summary", "pre"}, names
    for tag, attrs in tags:
        for key, value in attrs:
            assert not key.startswith("on"), (tag, key, value)
            assert key in {"lang", "charset", "http-equiv", "content", "class", "alt", "src"}, (tag, key)
            if key == "src":
                assert (value or "").startswith("data:image/png;base64,")
            if key == "class":
                assert value in {"l", "HOLDS", "VIOLATED", "UNKNOWN", "note"}, value
    assert "url(" not in low and "@import" not in low
    assert "default-src 'none'" in html  # the CSP header


def test_renders_minimal_and_degenerate_certificates() -> None:
    cert = {
        "format": "sarpdsl-certificate",
        "version": 1,
        "verdict": "HOLDS",
        "constraints": [
            {"name": "c", "domain": "d", "verdict": "HOLDS", "upper_bound": -1.0, "threshold": 0.0},
            {"name": "c2", "domain": "d", "verdict": "UNKNOWN", "upper_bound": float("inf"), "threshold": 0.0},
        ],
        # eps = 0 in dim 1: zero-width boxes must still render and dim 1 must not be picked over dim 0/2
        "regions": [
            {"constraint": "c", "domain": "d", "box": b, "lower": [b, 0.0, -0.1], "upper": [b + 0.1, 0.0, 0.1],
             "verdict": "HOLDS"}
            for b in range(3)
        ],
    }
    html = render_certificate_html(cert)
    assert "None: no constraint is VIOLATED." in html
    assert ">inf<" in html
    assert "s[1]" not in _strip_images(html)


def test_projection_picks_dims_that_separate_verdicts() -> None:
    rng = np.random.default_rng(1)
    lo = rng.uniform(-1, 0, size=(40, 6))
    hi = lo + 0.5
    verdicts = ["VIOLATED" if lo[i, 4] > -0.5 else "HOLDS" for i in range(40)]
    d0, d1 = pick_projection_dims(lo, hi, verdicts)
    assert d0 == 4 and d1 != 4
    hi[:, 3] = lo[:, 3]  # zero extent in dim 3 over every region? no: centres still spread; make it constant
    lo[:, 3] = 0.0
    hi[:, 3] = 0.0
    assert 3 not in pick_projection_dims(lo, hi, verdicts)


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda c: c.update(format="sarpdsl-repair"), "not a sarpdsl certificate"),
        (lambda c: c.update(version=3), "version 3"),
        (lambda c: c.update(verdict="SAFE"), "overall verdict"),
        (lambda c: c["constraints"][0].pop("threshold"), "lacks key"),
        (lambda c: c["constraints"][1].update(verdict="PROVED"), "PROVED"),
        (lambda c: c.update(constraints={}), "must be a list"),
    ],
)
def test_validation_rejects_malformed(mutate: Any, match: str) -> None:
    cert = copy.deepcopy(example_certificate())
    mutate(cert)
    with pytest.raises(CertificationError, match=match):
        validate_certificate(cert)
    with pytest.raises(CertificationError):
        render_certificate_html(cert)


def test_load_certificate_errors(tmp_path: Path) -> None:
    with pytest.raises(CertificationError, match="no such"):
        load_certificate(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CertificationError, match="not a JSON file"):
        load_certificate(bad)
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps(example_certificate()))
    assert load_certificate(ok)["verdict"] == "VIOLATED"
