"""Self-contained HTML pages: verdict tables, plain tables, embedded PNG figures.

Every report the tool writes (``report.html``, ``validation.html``, ``diff.html``) is one file
that a browser opens without a network or the files beside it: images are ``data:`` URIs.
Figures are ``matplotlib.figure.Figure`` objects made without pyplot, so no global backend state
is touched.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Iterable, Sequence
from typing import Any

from ..verdict import Check, worst


def figure_png(fig: Any, dpi: int = 96) -> bytes:
    """PNG bytes of a matplotlib ``Figure`` (made with ``Figure()``, not pyplot)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def image(png: bytes, alt: str, caption: str = "") -> str:
    """A ``<figure>`` with the PNG embedded as a data URI."""
    data = base64.b64encode(png).decode("ascii")
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return (f'<figure><img alt="{html.escape(alt, quote=True)}" '
            f'src="data:image/png;base64,{data}">{cap}</figure>')


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if value != value:
            return "NaN"
        return f"{value:.4g}" if abs(value) < 1e5 else f"{value:.3e}"
    return html.escape("" if value is None else str(value))


def table(header: Sequence[str], rows: Iterable[Sequence[Any]], cls: str = "") -> str:
    """A plain HTML table; floats shown with 4 significant digits."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row) + "</tr>" for row in rows)
    attr = f' class="{cls}"' if cls else ""
    return f"<table{attr}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def verdict_table(checks: Sequence[Check]) -> str:
    """The checks with their status coloured, the overall verdict above them."""
    rows = []
    for c in checks:
        value = _cell(c.value) + (f" {html.escape(c.unit)}" if c.unit and c.value is not None else "")
        rows.append(f'<tr class="{c.status}"><td>{html.escape(c.name)}</td><td>{value}</td>'
                    f"<td>{html.escape(c.threshold)}</td>"
                    f'<td class="status">{c.status.upper()}</td><td>{html.escape(c.note)}</td></tr>')
    verdict = worst(c.status for c in checks)
    return (f'<p class="verdict {verdict}">Verdict: <b>{verdict.upper()}</b></p>'
            '<table class="verdict"><thead><tr><th>check</th><th>value</th><th>threshold</th>'
            f"<th>status</th><th>note</th></tr></thead><tbody>{''.join(rows)}</tbody></table>")


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; margin-top: 2em; }
.sub { color: #666; margin-top: 0; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #ddd; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
tr.pass td.status { background: #c8efc8; } tr.warn td.status { background: #ffe9a8; }
tr.fail td.status { background: #f7b9b9; } tr.info td.status { background: #e4e9f2; }
p.verdict { font-size: 1.3em; padding: 0.3em 0.6em; display: inline-block; }
p.verdict.pass { background: #c8efc8; } p.verdict.warn { background: #ffe9a8; }
p.verdict.fail { background: #f7b9b9; } p.verdict.info { background: #e4e9f2; }
figure { display: inline-block; margin: 0.6em; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.9em; max-width: 560px; }
"""


def page(title: str, body: str, subtitle: str = "") -> str:
    """A complete HTML document around ``body`` (already HTML)."""
    sub = f'<p class="sub">{html.escape(subtitle)}</p>' if subtitle else ""
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head>"
            f"<body><h1>{html.escape(title)}</h1>{sub}\n{body}\n</body></html>\n")


def section(title: str, *parts: str) -> str:
    """An ``<h2>`` section of already-rendered parts."""
    return f"<section><h2>{html.escape(title)}</h2>{''.join(parts)}</section>\n"


def paragraph(text: str) -> str:
    return f"<p>{html.escape(text)}</p>"
