"""Text, Markdown and HTML building blocks shared by the report and the study.

Numbers for people (``fmt_number``) and back (``parse_number``), aligned
plain-text tables, Markdown table rows, HTML tables and the self-contained
page that wraps them, and rich tables for a terminal. They take header and
body cells (lists of strings), so that every format of a report or a study
shows the same text.
"""

from __future__ import annotations

import html
import math
from typing import Any, Sequence

#: the style sheet of every page pointsss writes (report.html, study.html)
PAGE_CSS = """
body { font-family: system-ui, sans-serif; margin: 24px; color: #222; background: #fff; }
h1 { font-size: 20px; } h2 { font-size: 16px; margin-top: 28px; }
table { border-collapse: collapse; font-size: 13px; }
th, td { border: 1px solid #bbb; padding: 4px 8px; text-align: right; white-space: nowrap; }
th { background: #e8eef6; } td:first-child, th:first-child { text-align: left; }
tr.total td { font-weight: bold; background: #f4f4f4; }
.frames { display: flex; flex-wrap: wrap; gap: 16px; }
.frame { border: 1px solid #ccc; padding: 8px; }
.frame img { display: block; margin: 4px 0; image-rendering: pixelated; }
.note { color: #a33; font-size: 12px; } .meta { color: #555; font-size: 12px; }
.ok { color: #161; } .bad { color: #a11; }
"""


def fmt_number(v: float | None) -> str:
    """A number for people: 4 significant figures at most, never an exponent above 1e-4."""
    if v is None:
        return "-"
    if not math.isfinite(v):
        return str(v)
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 1000:
        return f"{v:.0f}"
    if a >= 100:
        return f"{v:.1f}"
    if a >= 10:
        return f"{v:.2f}"
    if a >= 1:
        return f"{v:.3f}"
    return f"{v:#.3g}"


def parse_number(cell: str) -> float | None:
    """The number at the start of a table cell ("1.25 MB (max)" -> 1.25); None for "-"."""
    token = cell.strip().split(" ", 1)[0].replace("*", "")
    if token in ("", "-"):
        return None
    return float(token)


def plain_table(header: list[str], body: list[list[str]]) -> str:
    """Aligned columns (the first left, the others right), a rule under the header and one above the
    last row (the totals row; pass a row of empty cells last for a table without one)."""
    widths = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(header)]

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    rule = "  ".join("-" * w for w in widths)
    out = [line(header), rule, *(line(r) for r in body[:-1]), rule, line(body[-1])]
    return "\n".join(out)


def md_row(cells: Sequence[str]) -> str:
    """One Markdown table row, ``|`` in a cell escaped."""
    return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"


def md_rule(columns: int, *, numbers: bool = True) -> str:
    """The Markdown line under a header: the first column left, the others right-aligned with ``numbers``."""
    return "|" + "|".join(["---"] + ["---:" if numbers else "---"] * (columns - 1)) + "|"


def html_table(header: list[str], body: list[list[str]], *, total_last: bool = False, cls: str = "",
               row_classes: Sequence[str] | None = None) -> str:
    """An HTML table, every cell escaped; ``total_last`` marks the last row as the totals row and
    ``row_classes`` gives each body row a class ("" for none)."""
    out = [f'<table class="{cls}">' if cls else "<table>",
           "<thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr></thead><tbody>"]
    for i, r in enumerate(body):
        row_cls = "total" if total_last and i == len(body) - 1 else (row_classes[i] if row_classes else "")
        out.append((f'<tr class="{row_cls}">' if row_cls else "<tr>")
                   + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def html_page(title: str, body: Sequence[str], *, extra_css: str = "") -> str:
    """A self-contained HTML page: ``title`` as its title and heading, then the ``body`` fragments."""
    return "\n".join([
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{html.escape(title)}</title>",
        f"<style>{PAGE_CSS}{extra_css}</style></head><body>", f"<h1>{html.escape(title)}</h1>",
        *body, "</body></html>"]) + "\n"


def is_terminal(out: Any) -> bool:
    return bool(getattr(out, "isatty", lambda: False)())


def rich_table(title: str, header: Sequence[str], body: Sequence[Sequence[str]], *, first_left: bool = True,
               styles: Sequence[str | None] | None = None, end_section_last: bool = False) -> Any:
    """A rich Table of these cells (imported here, for a terminal only): the first column left-aligned
    with ``first_left``, the others right; ``styles`` per row; the last row closes a section with
    ``end_section_last`` (a totals row)."""
    from rich.table import Table

    table = Table(title=title)
    for i, h in enumerate(header):
        table.add_column(h, justify="left" if i == 0 and first_left else "right")
    for i, r in enumerate(body):
        last = i == len(body) - 1
        table.add_row(*r, style=styles[i] if styles else None, end_section=end_section_last and last)
    return table
