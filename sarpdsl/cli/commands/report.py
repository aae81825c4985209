"""``sarp report CERT.json [--out FILE]``: re-render an existing certificate JSON as HTML.

The JSON's format tag and version are checked first; anything else is a clear error
(exit status 2). The HTML is written atomically next to the JSON by default.
"""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "report"
HELP = "re-render a certificate.json as a self-contained HTML report"

__all__ = ["NAME", "HELP", "add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("certificate", help="a certificate.json written by `sarp certify`")
    p.add_argument("--out", default=None, help="HTML file to write (default: the JSON's name with .html)")


def run(args: argparse.Namespace) -> int:
    from sarpdsl.certification.report import load_certificate, render_certificate_html
    from sarpdsl.errors import CertificationError, OutputError
    from sarpdsl.files import check_input_file, check_output_file
    from sarpdsl.networks.models import atomic_write_bytes
    src = check_input_file(args.certificate, "certificate file", CertificationError)
    out = Path(args.out) if args.out else src.with_suffix(".html")
    if args.out:  # before reading anything: one line, exit 2
        check_output_file(out, "--out", f"e.g. --out {out / (src.stem + '.html')}")
    else:
        check_output_file(out, "the default output", "pass --out FILE.html")
    if out.resolve() == src.resolve():
        raise OutputError(f"{out}: refusing to overwrite the certificate JSON with HTML; pass another --out")
    cert = load_certificate(src)
    atomic_write_bytes(out, render_certificate_html(cert).encode("utf-8"))
    print(f"{cert['verdict']}: wrote {out}")
    return 0
