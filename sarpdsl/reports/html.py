"""Shared helpers for self-contained HTML reports (no network loads, everything escaped)."""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Iterable, Sequence
from typing import Any

__all__ = ["esc", "page", "table", "figure_img", "new_figure"]

# Laptop width (1280 px) is the design target: the page is at most 1240 px wide and tables are
# compact; a table wider than the page scrolls sideways instead of being cut off.
_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;max-width:1240px;margin:2em auto;padding:0 1em;color:#222}
h1,h2,h3{font-weight:600}
table{border-collapse:collapse;margin:1em 0;font-size:.88em;display:block;max-width:100%;overflow-x:auto}
td,th{border:1px solid #ccc;padding:.25em .45em;text-align:right} th{background:#f3f3f3;vertical-align:bottom}
td.l,th.l{text-align:left} .HOLDS{color:#0a0;font-weight:600} .VIOLATED{color:#c00;font-weight:600}
.UNKNOWN{color:#c80;font-weight:600} pre{background:#f7f7f7;padding:.6em;overflow-x:auto} img{max-width:100%}
.note{background:#fff8e0;border-left:4px solid #e0b000;padding:.5em 1em}
"""


def esc(value: Any) -> str:
    """HTML-escape any user-supplied value (quotes included)."""
    return html.escape(str(value), quote=True)


def page(title: str, body: str) -> str:
    """A complete HTML document. ``body`` must already be escaped HTML."""
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; style-src 'unsafe-inline'\">"
        f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>\n{body}\n</body></html>\n"
    )


def table(header: Sequence[str], rows: Iterable[Sequence[Any]], *, left_cols: int = 1) -> str:
    """An escaped HTML table; the first ``left_cols`` columns are left-aligned."""
    def cell(tag: str, i: int, v: Any) -> str:
        cls = ' class="l"' if i < left_cols else ""
        if isinstance(v, float):
            v = f"{v:.6g}"
        text = esc(v)
        if text in ("HOLDS", "VIOLATED", "UNKNOWN"):
            cls = f' class="{text}"'
        return f"<{tag}{cls}>{text}</{tag}>"

    head = "<tr>" + "".join(cell("th", i, h) for i, h in enumerate(header)) + "</tr>"
    body = "".join("<tr>" + "".join(cell("td", i, v) for i, v in enumerate(r)) + "</tr>" for r in rows)
    return f"<table>{head}{body}</table>"


def new_figure(width: float = 6.0, height: float = 3.2) -> Any:
    """A matplotlib (figure, axes) pair on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(width, height))


def figure_img(fig: Any, alt: str) -> str:
    """Embed a matplotlib figure as an inline base64 PNG ``<img>`` and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img alt="{esc(alt)}" src="data:image/png;base64,{data}">'
